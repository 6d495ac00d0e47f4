"""Results pinned: three cells of `scripts/results_digest.py` (the paper's A2C and E-A2C on
CartPole-v0, ppo's cleanrl on CartPole-v1) give the per-seed curves recorded in
`scripts/results_digest.json`, bit for bit. A change that moves them on purpose records the
digests again (`python scripts/results_digest.py --out scripts/results_digest.json`)."""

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
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and "unchanged" in done.stdout, done.stdout + done.stderr
