"""Results pinned: three cells of `scripts/results_digest.py` (the paper's A2C and E-A2C on
CartPole-v0, ppo's cleanrl on CartPole-v1) give the per-seed curves recorded in
`scripts/results_digest.json`, bit for bit. A change that moves them on purpose records the
digests again (`python scripts/results_digest.py --out scripts/results_digest.json`). The cells
run as `evoac` runs them: without the suite's fast-compile flag (`conftest.FAST_COMPILE_FLAG`),
which rounds differently."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PINNED = ("a2c-paper-CartPole-v0", "ea2c-paper-CartPole-v0", "ppo-cleanrl-CartPole-v1")


def test_pinned_cells_give_the_recorded_per_seed_results():
    script, recorded = (
        ROOT / "scripts" / "results_digest.py",
        ROOT / "scripts" / "results_digest.json",
    )
    command = [sys.executable, str(script), "--check", str(recorded), "--cells", ",".join(PINNED)]
    flags = os.environ.get("XLA_FLAGS", "").split()
    production = {
        **os.environ,
        "XLA_FLAGS": " ".join(f for f in flags if "optimization_level" not in f),
    }
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=production)
    assert done.returncode == 0 and "unchanged" in done.stdout, done.stdout + done.stderr
