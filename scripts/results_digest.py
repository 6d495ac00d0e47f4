"""Digests of per-seed results on small cells, to show that a change moved no result.

    python scripts/results_digest.py --out /tmp/after.json           # this tree
    python scripts/results_digest.py --check scripts/results_digest.json

Each cell trains in memory (nothing written but `--out`) with its seeds split over 2 CPU
devices, and its digest is the SHA-256 of its `curves.csv`: every seed's training returns,
episodes and steps, and evaluations, per iteration. The cells: the paper presets on
CartPole-v0 (seeds 0-7, 300 episodes), ppo's cleanrl and eppo's cleanrl on CartPole-v1 (seeds
0-3, 8,192 and 16,384 steps). `--check FILE` compares with a recorded digest file and exits 1
on any difference; `--cells a,b` checks only those (`tests/experiments/test_digests.py` pins
three). A change that moves results on purpose records a new file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import evoac

PAPER_CELL = {"num_seeds": 8, "max_episodes": 300}
CELLS = {
    **{
        f"{algo}-paper-CartPole-v0": (algo, "CartPole-v0", "paper", PAPER_CELL)
        for algo in ("a2c", "es", "es-best", "vanilla-ea2c", "ea2c")
    },
    "ppo-cleanrl-CartPole-v1": (
        "ppo", "CartPole-v1", "cleanrl", {"num_seeds": 4, "max_episodes": 0, "max_steps": 8192}
    ),
    "eppo-cleanrl-CartPole-v1": (
        "eppo", "CartPole-v1", "cleanrl", {"num_seeds": 4, "max_episodes": 0, "max_steps": 16384}
    ),
}  # fmt: skip


def digests(names: list[str] | None = None) -> dict[str, str]:
    """The digest of each cell in `names` (default all)."""
    from evoac.api import configure
    from evoac.runner import train_in_memory

    out = {}
    for name in names or list(CELLS):
        algo, env, preset, budget = CELLS[name]
        settings = {"env_id": env, "preset": preset, "eval_every": 100, "eval_episodes": 10,
                    "devices": 2, **budget}  # fmt: skip
        run, config = configure(algo, settings)
        files = train_in_memory(run, config, progress=False)
        curves = files["curves.csv"]
        curves = curves if isinstance(curves, bytes) else curves.encode()
        out[name] = hashlib.sha256(curves).hexdigest()
        print(f"{name}: {out[name][:16]}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the digests here (JSON)")
    parser.add_argument("--check", type=Path, help="compare with this digest file")
    parser.add_argument("--cells", help="comma-separated cells (default all): " + ", ".join(CELLS))
    opts = parser.parse_args()
    names = [n.strip() for n in opts.cells.split(",")] if opts.cells else None
    for name in names or ():
        if name not in CELLS:
            parser.error(f"--cells: {name!r} is not one of {', '.join(CELLS)}")
    evoac.configure_jax()
    found = digests(names)
    if opts.out:
        opts.out.write_text(json.dumps(found, indent=2) + "\n")
    if opts.check:
        recorded = json.loads(opts.check.read_text())
        moved = [name for name in found if recorded.get(name) != found[name]]
        print("unchanged" if not moved else f"moved: {', '.join(moved)}")
        sys.exit(1 if moved else 0)


if __name__ == "__main__":
    main()
