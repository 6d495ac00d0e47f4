"""What `--log tensorboard` costs: the same run timed with and without it, in one process.

    python benchmarks/logging_overhead.py [--algo a2c] [--seeds 100] [--repeats 5]
                                          [--max-episodes E] [--no-early-stop]

Needs the `log` extra (`pip install -e '.[log]'`). Every variant writes its run directory
(checkpoints, curves.csv and summary.partial.json after every chunk), so the ratio is what
the logging adds; the program is compiled once, before the timed runs, which take turns so
that the machine's drift touches every variant alike. Prints each variant's median wall
time, its ratio to the run without logging, and the scalars it wrote.

On a shared machine the runs' spread can exceed what logging costs, so it also replays the
logging alone: the run's rows (from its checkpoint), chunk by chunk, through the same logger,
with as many reported-metric columns as the algorithm reports; that host time over the
run's median wall time is an upper bound on the share logging takes (in a run, part of it
overlaps the next chunk).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import evoac

evoac.configure_jax()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from evoac.algorithms.registry import build_config, default_budget  # noqa: E402
from evoac.runner import RunConfig, Trainer, rundir, train  # noqa: E402
from evoac.runner.loggers import LogSettings, RunLogger  # noqa: E402
from evoac.runner.program import reported_metrics  # noqa: E402

VARIANTS = {
    "no --log": None,
    "--log tensorboard": LogSettings(("tensorboard",)),
    "--log tensorboard --log-per-seed": LogSettings(("tensorboard",), per_seed=True),
}


def scalars_written(logdir: Path) -> int | None:
    """How many scalar values the event files in `logdir` hold (None without tensorboard)."""
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        return None
    events = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    events.Reload()
    return sum(len(events.Scalars(tag)) for tag in events.Tags()["scalars"])


def replay_logging(out: Path, log: LogSettings, logdir: Path) -> float:
    """Seconds the logger takes for the run in `out`, its rows fed chunk by chunk."""
    record = json.loads((out / "config.json").read_text())
    _, run, algo_config = rundir.read_run_config(out)
    trainer = Trainer(run, algo_config)
    history = rundir.load_checkpoint(out, trainer, rundir.config_digest(record)).history
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(trainer.algorithm.init, key)
    metrics = jax.eval_shape(trainer.algorithm.step, state, key)[1]
    rows = dict(history.columns)
    for name in reported_metrics(metrics):  # values do not matter for the cost, the count does
        rows[name] = rows["return_mean"] * 0.5
    per_chunk = trainer.chunk_blocks * trainer.iterations_per_block
    chunk_of_row = (rows["iteration"] - 1) // per_chunk
    begin = time.perf_counter()
    with RunLogger(log, logdir, record, first_iteration=1) as logger:
        for chunk in np.unique(chunk_of_row):
            keep = chunk_of_row == chunk
            logger.log_chunk({name: column[keep] for name, column in rows.items()}, 1.0)
    return time.perf_counter() - begin


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="a2c")
    parser.add_argument("--env", default="CartPole-v0")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--max-episodes", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--no-early-stop", action="store_true", help="every seed trains its whole budget"
    )
    args = parser.parse_args()
    budget = args.max_episodes or default_budget(args.algo, "paper")[0]
    run = RunConfig(
        algo=args.algo,
        env_id=args.env,
        num_seeds=args.seeds,
        max_episodes=budget,
        early_stop=not args.no_early_stop,
    )
    config = build_config(args.algo)
    times: dict[str, list[float]] = {name: [] for name in VARIANTS}
    ratios: dict[str, list[float]] = {name: [] for name in VARIANTS}
    scalars: dict[str, int | None] = {}
    replayed: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        train(run, config, Path(tmp) / "warm-up", progress=False)  # compiles the program
        for repeat in range(args.repeats):
            for index, (name, log) in enumerate(VARIANTS.items()):
                out = Path(tmp) / f"run-{repeat}-{index}"
                begin = time.perf_counter()
                summary = train(run, config, out, progress=False, log=log)
                times[name].append(time.perf_counter() - begin)
                ratios[name].append(times[name][-1] / times["no --log"][-1])  # back to back
                if repeat == 0 and log is not None:
                    scalars[name] = scalars_written(out / "tensorboard")
        for index, (name, log) in enumerate(VARIANTS.items()):
            if log is not None:
                replayed[name] = min(
                    replay_logging(Path(tmp) / "warm-up", log, Path(tmp) / f"replay-{index}-{i}")
                    for i in range(3)
                )
    base = statistics.median(times["no --log"])
    print(
        f"{args.algo} on {args.env}, {args.seeds} seeds, {budget} episodes each"
        f"{' (no early stop)' if args.no_early_stop else ''} "
        f"({summary['train_steps_total']:,} env steps a run), {args.repeats} runs each, "
        "compiled ahead; median wall time, median ratio to the run before it without --log:"
    )
    for name, values in times.items():
        written = f", {scalars[name]:,} scalars" if scalars.get(name) else ""
        print(
            f"  {name:<34} {statistics.median(values):6.2f} s  "
            f"ratio {statistics.median(ratios[name]):.3f}  "
            f"(min {min(values):.2f}, max {max(values):.2f}{written})"
        )
    print("the logging alone, replayed on the run's rows (host seconds, share of the median run):")
    for name, seconds in replayed.items():
        print(f"  {name:<34} {seconds:6.3f} s  {seconds / base:6.1%}")


if __name__ == "__main__":
    main()
