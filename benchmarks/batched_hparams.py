"""Batched hyperparameters: a grid of trials as one compiled program against the same trials
trained one after another, timed from process start to exit.

    python benchmarks/batched_hparams.py [--algo a2c] [--field actor_lr]
        [--values 0.003,0.01,0.03,0.1] [--seeds 100] [--max-episodes 100] [--repeats 1]

Three ways, each writing every trial's run directory with no compilation cache (every
process compiles what it runs): the grid as one batch in one process (`train_batched`); each
trial in a process of its own, one after another (`evoac train` once per value, the issue's
baseline); and the trials one after another in one process (`train` per value: imports paid
once). Prints each way's seconds (the median of `--repeats`, taking turns), the ratios, and
how many seeds of the batch have the per-seed results (summary.json) of their trial run alone.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def worker(args: argparse.Namespace) -> None:
    import evoac

    evoac.configure_jax()
    from evoac.algorithms.registry import build_config
    from evoac.runner import RunConfig, train
    from evoac.runner.batched import train_batched

    run = RunConfig(algo=args.algo, num_seeds=args.seeds, max_episodes=args.max_episodes or 1000)
    configs = [build_config(args.algo, overrides={args.field: v}) for v in args.values]
    outs = [Path(args.out) / f"{args.field}={v}" for v in args.values]
    if args.worker == "batch":
        train_batched(run, configs, outs, progress=False)
        return
    for config, out in zip(configs, outs, strict=True):
        train(run, config, out, progress=False)


def timed(args: argparse.Namespace, way: str, out: Path) -> float:
    """Seconds of `way`: its worker processes, one after another, from start to exit."""
    env = os.environ | {"EVOAC_COMPILATION_CACHE": "0"}
    command = [sys.executable, __file__, "--out", str(out), "--algo", args.algo]
    command += ["--field", args.field, "--seeds", str(args.seeds)]
    command += ["--max-episodes", str(args.max_episodes)]
    grids = [args.values] if way != "processes" else [[v] for v in args.values]
    start = time.perf_counter()
    for values in grids:
        worker = "batch" if way == "batch" else "serial"
        values = ",".join(map(str, values))
        subprocess.run([*command, "--worker", worker, "--values", values], env=env, check=True)
    return time.perf_counter() - start


def same_seeds(batched: Path, serial: Path) -> tuple[int, int]:
    """(seeds whose per-seed results agree, seeds) over every trial of the grid."""
    same = total = 0
    for trial in sorted(p.name for p in batched.iterdir()):
        ours = json.loads((batched / trial / "summary.json").read_text())["per_seed"]
        alone = json.loads((serial / trial / "summary.json").read_text())["per_seed"]
        same += sum(a == b for a, b in zip(ours, alone, strict=True))
        total += len(alone)
    return same, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", default="a2c")
    parser.add_argument("--field", default="actor_lr")
    parser.add_argument("--values", default="0.003,0.01,0.03,0.1")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--max-episodes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--worker", choices=("batch", "serial"), help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.values = [float(v) for v in args.values.split(",")]
    if args.worker:
        worker(args)
        return
    ways = {
        "batch": "one batch, one process",
        "processes": "a process per trial, one after another",
        "one-process": "the trials one after another in one process",
    }
    times: dict[str, list[float]] = {way: [] for way in ways}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for way in ways:
                times[way].append(timed(args, way, Path(tmp) / f"{way}{repeat}"))
        same, total = same_seeds(Path(tmp) / "batch0", Path(tmp) / "processes0")
    median = {way: statistics.median(times[way]) for way in ways}
    grid = f"{args.field} in {args.values}"
    print(f"{args.algo} on CartPole-v0, {grid} x {args.seeds} seeds, {args.max_episodes} episodes")
    for way, text in ways.items():
        ratio = median[way] / median["batch"]
        runs = ", ".join(f"{t:.1f}" for t in times[way])
        print(f"  {text:45s} {median[way]:6.1f} s  ({ratio:.2f}x the batch's; runs {runs})")
    print(f"  per-seed results equal to the trial run alone: {same} of {total} seeds")


if __name__ == "__main__":
    main()
