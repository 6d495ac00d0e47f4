"""`evoac sweep`: the command (`cli.build_app` adds `evoac train`'s run options to it)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer

EXECUTOR_FLAGS = ("executor", "workers", "ray_address", "cpus_per_trial", "resume")
"""The options `--resume` takes: how to run, not what."""
SPEC_FLAGS = {"env_id": "env", "num_seeds": "seeds"}
"""Run options whose spec key is named otherwise."""


def sweep(
    ctx: typer.Context,
    spec_file: Annotated[
        Path | None,
        typer.Argument(
            metavar="[SPEC]",
            help="sweep spec, .toml or .yaml (its keys named as these options); options given "
            "here replace its top-level keys",
        ),
    ] = None,
    algo: Annotated[
        list[str] | None,
        typer.Option(help="algorithm(s), comma-separated or repeated (see `evoac list`)"),
    ] = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            help="field=a,b,c: a grid over an algorithm config field, repeatable (lists as "
            "JSON: actor_hidden=[32],[64,64])"
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="field=value, the same in every trial (as evoac train's)"),
    ] = None,
    sample: Annotated[
        int | None,
        typer.Option(help="N random points from the --range fields (and the --grid values)"),
    ] = None,
    range_: Annotated[
        list[str] | None,
        typer.Option("--range", help="field=LOW:HIGH or field=LOW:HIGH:log, for --sample"),
    ] = None,
    sample_seed: Annotated[int | None, typer.Option(help="seed of the random points [0]")] = None,
    sampler: Annotated[
        str | None,
        typer.Option(
            metavar="random|tpe",
            help="how --sample draws its points: at random up front, or one at a time by "
            "optuna's TPE from the results so far (needs the tune extra) [random]",
        ),
    ] = None,
    pruner: Annotated[
        str | None,
        typer.Option(
            metavar="none|median|halving",
            help="tpe: end a trial at an evaluation where it trails the others (optuna's "
            "MedianPruner or SuccessiveHalvingPruner) [none]",
        ),
    ] = None,
    objective: Annotated[
        str | None,
        typer.Option(
            metavar="final_return|mean_eval_return",
            help="tpe: what it maximises, over the seeds: the last evaluation's return, or "
            "the mean over all evaluations [final_return]",
        ),
    ] = None,
    seed_block: Annotated[
        int | None,
        typer.Option(help="seeds per trial: --seeds 100 --seed-block 50 makes 2 trials [all]"),
    ] = None,
    batch: Annotated[
        bool | None,
        typer.Option(
            "--batch/--no-batch",
            help="train trials that differ only in batchable fields (learning rates, gamma, "
            "noise std, ...) as one program each [no]",
        ),
    ] = None,
    rank_by: Annotated[
        str | None,
        typer.Option(
            help="best.md's metric: MEASURE_UNIT (KM median; first_hit|solved, "
            "episodes|iterations|steps) or MEASURE_rate [solved_episodes]"
        ),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="sweep directory [runs/sweep-TIME]")] = None,
    resume: Annotated[
        Path | None,
        typer.Option(metavar="DIR", help="finish the sweep in DIR (its spec from sweep.json)"),
    ] = None,
    executor: Annotated[
        str, typer.Option(metavar="local|ray", help="where the trials run")
    ] = "local",
    workers: Annotated[
        int,
        typer.Option(
            help="local: processes training trials side by side, each on its share of the "
            "cores (1: here, one trial after the other)"
        ),
    ] = 1,
    ray_address: Annotated[
        str | None,
        typer.Option(
            metavar="auto|HOST:PORT",
            help="ray: the cluster (auto: the running one) [the running one, else a new local one]",
        ),
    ] = None,
    cpus_per_trial: Annotated[
        int, typer.Option(help="ray: CPUs (and JAX CPU devices) each trial's task takes")
    ] = 1,
    **run: Any,
) -> None:
    """Train every trial of a sweep (algorithms x envs x presets x grid points x seed blocks),
    each a run directory under OUT/trials, then write OUT/sweep.csv, best.md and figures.

    --env and --preset take comma-separated lists. A killed sweep continues with `evoac
    sweep --resume DIR`; running a finished one again does nothing.
    """
    from evoac.errors import EvoacError
    from evoac.experiments import sweep as sweeps

    given = [
        name
        for name in ctx.params
        if name != "spec_file" and ctx.get_parameter_source(name).name != "DEFAULT"
    ]
    how = {
        "executor": executor,
        "workers": workers,
        "ray_address": ray_address,
        "cpus_per_trial": cpus_per_trial,
    }
    if resume is not None:
        others = [name for name in given if name not in EXECUTOR_FLAGS]
        if others or spec_file is not None:
            shown = ["SPEC"] * (spec_file is not None) + [_flag(ctx, n) for n in others]
            raise EvoacError(
                f"--resume takes the sweep from {str(resume / sweeps.SWEEP_FILE)!r}; drop "
                f"{', '.join(shown)} (allowed with it: --executor, --workers, --ray-address, "
                "--cpus-per-trial)"
            )
        _print_best(sweeps.sweep_resume(resume, **how))
        return
    spec = sweeps.read_spec(spec_file) if spec_file is not None else {}
    keys = {"sample": sample, "sample_seed": sample_seed, "seed_block": seed_block}
    keys |= {"sampler": sampler, "pruner": pruner, "objective": objective}
    keys["rank_by"] = rank_by
    keys["batch"] = batch
    keys |= {SPEC_FLAGS.get(n, n): v for n, v in run.items() if n in given}
    if isinstance(keys.get("seeds"), tuple):
        keys["seeds"] = list(keys["seeds"])
    flags = sweeps.spec_from_flags(algo or [], grid or [], set_ or [], range_ or [], **keys)
    spec |= {k: v for k, v in flags.items() if _flag_key(k, given)}
    if out is None:
        out = Path("runs") / f"sweep-{datetime.now():%Y%m%d-%H%M%S}"
    _print_best(sweeps.sweep(spec, out, **how))


def _print_best(paths: dict[str, Path]) -> None:
    print(paths["best.md"].read_text())
    print(f"results: {paths['best.md'].parent}")


def _flag_key(key: str, given: list[str]) -> bool:
    """Whether spec key `key` came from a flag given on the command line."""
    names = {"set": "set_", "ranges": "range_", "env": "env_id", "seeds": "num_seeds"}
    return names.get(key, key) in given


def _flag(ctx: typer.Context, name: str) -> str:
    param = next(p for p in ctx.command.params if p.name == name)
    return param.opts[0]
