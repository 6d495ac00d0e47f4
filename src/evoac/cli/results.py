"""The `evoac reproduce` and `evoac plot` commands: experiments and their tables and figures
(`evoac.experiments`: reproduce, suites, sweep). `evoac.cli` registers them."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def reproduce(
    env: Annotated[str, typer.Option("--env", help="environment id")] = "CartPole-v0",
    seeds: Annotated[
        int | None, typer.Option(help="seeds per algorithm [100; a suite's own]")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="output directory [runs/reproduce; runs/suite-NAME]")
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            help="preset(s) of every algorithm, comma-separated: paper, tuned, mountaincar, "
            "rlzoo [CartPole-v0 paper,rlzoo; MountainCar-v0 paper,mountaincar,rlzoo; else paper]"
        ),
    ] = None,
    algos: Annotated[
        str | None, typer.Option(help="comma-separated algorithms [the paper's five systems]")
    ] = None,
    max_episodes: Annotated[
        int | None,
        typer.Option(
            help="training-episode budget every preset counted in episodes shares "
            "[CartPole-v0 10000, MountainCar-v0 5000, else 10000]"
        ),
    ] = None,
    variants: Annotated[
        str,
        typer.Option(
            help="candidate actions, comma-separated: greedy (argmax or the mean), sampled, "
            "or both; algorithms with one variant run it"
        ),
    ] = "greedy,sampled",
    early_stop: Annotated[
        bool, typer.Option(help="a seed stops once it has hit and solved (results unchanged)")
    ] = True,
    overwrite: Annotated[
        bool, typer.Option(help="retrain runs already in --out (default: reuse or resume them)")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
    suite: Annotated[
        str | None, typer.Option(help="a suite instead (eppo): its algorithms, envs and budgets")
    ] = None,
    envs: Annotated[str | None, typer.Option(help="--suite: only these envs, a,b,...")] = None,
    max_steps: Annotated[
        int | None,
        typer.Option(
            help="env steps per seed: a suite's, or the runs of presets counted in steps "
            "(rlzoo) [the preset's]"
        ),
    ] = None,
) -> None:
    """Train the paper's five systems (or a --suite); write tables, comparisons and figures."""
    from evoac.errors import EvoacError
    from evoac.experiments.reproduce import reproduce as run_reproduce

    bounded = {"--seeds": seeds, "--max-episodes": max_episodes, "--max-steps": max_steps}
    for flag, value in bounded.items():
        if value is not None and value < 1:
            raise EvoacError(f"{flag}={value} is out of range; expected >= 1")
    if out is None:
        out = Path("runs") / (f"suite-{suite}" if suite is not None else "reproduce")
    if suite is not None:
        from evoac.experiments.suites import run_suite

        paths = run_suite(suite, out, envs, seeds, max_steps, not quiet, overwrite)
        print((out / "suite.md").read_text() + f"figures and tables: {out} ({len(paths)} files)")
        return
    if envs is not None:
        raise EvoacError("--envs goes with --suite; without one, use --env")
    names = None if algos is None else [a.strip() for a in algos.split(",") if a.strip()]
    chosen = [v.strip() for v in variants.split(",") if v.strip()]
    paths = run_reproduce(
        env, seeds or 100, out, preset, names, max_episodes, early_stop=early_stop,
        progress=not quiet, overwrite=overwrite, variants=chosen, max_steps=max_steps,
    )  # fmt: skip
    print((out / "table.md").read_text())
    print(f"figures and tables: {out} ({len(paths)} files)")


def plot(
    run_dirs: Annotated[
        list[Path], typer.Argument(help="results directories (or a reproduce directory)")
    ],
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/plots"),
) -> None:
    """Redraw tables and figures from results files, without training; a sweep directory
    alone: its sweep.csv, best.md and figures; a `reproduce --suite` directory: its tables."""
    import json

    from evoac.experiments import sweep
    from evoac.experiments.reproduce import report

    if len(run_dirs) == 1 and (run_dirs[0] / "suite.json").is_file():
        from evoac.experiments.suites import report_suite_dir

        paths = report_suite_dir(run_dirs[0], out)
        print(f"wrote {len(paths)} files to {out}")
        return
    if len(run_dirs) == 1 and sweep.is_sweep_dir(run_dirs[0]):
        paths = sweep.write_sweep_report(run_dirs[0], out)
        print(f"wrote {len(paths)} files to {out}")
        return
    expanded: list[Path] = []
    for run_dir in run_dirs:
        manifest = run_dir / "reproduce.json"
        if sweep.is_sweep_dir(run_dir):  # beside other runs: its finished trials' runs
            expanded += sweep.finished_trial_dirs(run_dir)
        elif manifest.is_file():
            expanded += [run_dir / p for p in json.loads(manifest.read_text())["runs"]]
        else:
            expanded.append(run_dir)
    paths = report(expanded, out)
    print(f"wrote {len(paths)} files to {out}")
