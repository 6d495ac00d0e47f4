"""Two local sweep workers with one core each against the serial sweep on both cores.

    python benchmarks/sweep_workers.py [--algo a2c] [--configs 4] [--seeds 100]
                                       [--max-episodes 300] [--rounds 1]

The same sweep (`--configs` values of actor_lr, `--seeds` seeds each, no early stop, so every
configuration does the same work) runs as `evoac sweep` in a fresh process, once serially
(`--workers 1`: one trial after the other, each trial's seeds split over one CPU device per
core) and once with `--workers 2` (each worker process with one CPU device, one thread),
taking turns `--rounds` times. The compilation cache is off, so that each run compiles as a
first run does. Throughput is training env steps (summed over trials and seeds) per second
of the whole command's wall time, JAX's start and compiling included. Prints each run's
figures and the ratio of the workers' throughput to the serial one's (target: >= 0.9).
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

LEARNING_RATES = (0.003, 0.01, 0.03, 0.1, 0.3, 0.001, 0.002, 0.005)


def run_sweep(args: argparse.Namespace, out: Path, workers: int) -> dict:
    rates = ",".join(map(str, LEARNING_RATES[: args.configs]))
    command = [
        sys.executable,
        "-m",
        "evoac.cli",
        "sweep",
        "--algo",
        args.algo,
        "--grid",
        f"actor_lr={rates}",
        "--seeds",
        str(args.seeds),
        "--max-episodes",
        str(args.max_episodes),
        "--no-early-stop",
        "--workers",
        str(workers),
        "--out",
        str(out),
    ]
    env = os.environ | {"EVOAC_COMPILATION_CACHE": "0"}
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    summaries = [json.loads(p.read_text()) for p in out.glob("trials/*/summary.json")]
    steps = sum(s["train_steps_total"] for s in summaries)
    compile_s = sum(s["compile_time_s"] for s in summaries)
    return {"wall_s": wall, "steps": steps, "rate": steps / wall, "compile_s": compile_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="a2c")
    parser.add_argument("--configs", type=int, default=4)
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--max-episodes", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    if cores < 2:
        sys.exit("needs at least 2 cores")
    results: dict[int, list[dict]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.rounds):
            for workers in (1, 2):
                out = Path(tmp) / f"w{workers}-r{round_}"
                result = run_sweep(args, out, workers)
                results[workers].append(result)
                print(
                    f"workers {workers}: {result['wall_s']:.1f} s, {result['steps']:,} steps, "
                    f"{result['rate']:,.0f} steps/s (compile {result['compile_s']:.1f} s "
                    "summed over trials)",
                    flush=True,
                )
    serial = statistics.median(r["rate"] for r in results[1])
    parallel = statistics.median(r["rate"] for r in results[2])
    print(
        f"{args.configs} configs x {args.seeds} seeds of {args.algo}, {args.max_episodes} "
        f"episodes each, on {cores} cores: serial {serial:,.0f} steps/s, two workers "
        f"{parallel:,.0f} steps/s; ratio {parallel / serial:.2f} (target >= 0.90)"
    )


if __name__ == "__main__":
    main()
