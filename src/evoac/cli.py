"""Command-line interface: `evoac train | list` (and the commands other modules add)."""

from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer

try:
    from click import exceptions as click_errors
except ImportError:  # recent typer vendors click instead of depending on it
    from typer._click import exceptions as click_errors

from evoac.config import field_help, parse_set_args
from evoac.envs import ENV_SPECS, EvoacError
from evoac.es import STRATEGY_DESCRIPTIONS
from evoac.registry import ALGORITHMS, build_config, get_entry


def _config_fields_help() -> str:
    """The fields of every algorithm's config, for `--set`, from their declared docs."""
    lines = ["Fields for --set field=value, per algorithm (default in brackets):"]
    seen: dict[type, str] = {}
    for name, entry in ALGORITHMS.items():
        if entry.config_cls in seen:
            lines.append(f"\n\b\n{name}: same fields as {seen[entry.config_cls]}")
            continue
        seen[entry.config_cls] = name
        lines.append(f"\n\b\n{name}:")
        for field_name, text, default in field_help(entry.config_cls):
            lines.append(f"  {field_name:<22} {text} [{default}]")
    return "\n".join(lines)


app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="evoac: hybrid evolution strategies + actor-critic RL in JAX.",
)


@app.command(epilog=_config_fields_help(), context_settings={"max_content_width": 110})
def train(
    algo: Annotated[str, typer.Argument(help="algorithm name (see `evoac list`)")],
    env: Annotated[str, typer.Option("--env", help="environment id")] = "CartPole-v0",
    seed: Annotated[int, typer.Option(help="first seed; seeds are SEED..SEED+SEEDS-1")] = 0,
    seeds: Annotated[int, typer.Option(help="number of seeds trained at once")] = 10,
    max_episodes: Annotated[
        int | None, typer.Option(help="training-episode budget per seed [algorithm default]")
    ] = None,
    preset: Annotated[str, typer.Option(help="named configuration (see `evoac list`)")] = "paper",
    out: Annotated[Path | None, typer.Option(help="results directory [runs/ALGO-ENV-TIME]")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override a config field: field=value")
    ] = None,
    eval_every: Annotated[int, typer.Option(help="training episodes between evaluations")] = 50,
    eval_episodes: Annotated[int, typer.Option(help="episodes per evaluation")] = 100,
    early_stop: Annotated[
        bool, typer.Option(help="a seed stops once it is solved and has hit the threshold")
    ] = True,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """Train SEEDS seeds of ALGO at once and write the results directory."""
    from evoac.runner import RunConfig
    from evoac.runner import train as run_training

    entry = get_entry(algo)
    config = build_config(algo, preset, parse_set_args(set_ or []))
    run = RunConfig(
        algo=algo,
        env_id=env,
        preset=preset,
        seed=seed,
        num_seeds=seeds,
        max_episodes=max_episodes if max_episodes is not None else entry.default_max_episodes,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        early_stop=early_stop,
    )
    if out is None:
        out = Path("runs") / f"{algo}-{env}-{datetime.now():%Y%m%d-%H%M%S}"
    summary = run_training(run, config, out=out, progress=not quiet)
    _print_summary(summary, out)


def _print_summary(summary: dict, out: Path) -> None:
    agg = summary["aggregate"]
    fh, sv = agg["first_hit_episodes"], agg["solved_episodes"]

    def fmt(d: dict) -> str:
        if d["mean"] is None:
            return "never"
        lo, hi = d["ci95"]
        ci = f" [{lo:.0f}, {hi:.0f}]" if lo is not None else ""
        return f"{d['mean']:.1f}{ci}"

    n = len(summary["seeds"])
    print(
        f"{summary['algo']} on {summary['env']}, {n} seeds: "
        f"first hit {fmt(fh)} episodes ({agg['first_hit_rate']:.0%} of seeds), "
        f"solved {fmt(sv)} episodes ({agg['solved_rate']:.0%}); "
        f"{summary['wall_time_s']:.1f} s wall, {summary['steps_per_s']:.0f} env steps/s"
    )
    print(f"results: {out}")


@app.command()
def reproduce(
    env: Annotated[str, typer.Option("--env", help="environment id")] = "CartPole-v0",
    seeds: Annotated[int, typer.Option(help="seeds per algorithm")] = 100,
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/reproduce"),
    preset: Annotated[str, typer.Option(help="preset of every algorithm: paper or tuned")] = "paper",
    algos: Annotated[
        str, typer.Option(help="comma-separated algorithms")
    ] = "a2c,es,es-best,vanilla-ea2c,ea2c",
    max_episodes: Annotated[
        int | None, typer.Option(help="budget per seed [each algorithm's default]")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
) -> None:
    """Train the paper's five systems and write tables, comparisons and figures."""
    from evoac.reproduce import reproduce as run_reproduce

    if seeds < 1:
        raise EvoacError(f"--seeds {seeds} is not allowed; expected >= 1")
    if max_episodes is not None and max_episodes < 1:
        raise EvoacError(f"--max-episodes {max_episodes} is not allowed; expected >= 1")
    names = [a.strip() for a in algos.split(",") if a.strip()]
    paths = run_reproduce(env, seeds, out, preset, names, max_episodes, progress=not quiet)
    print((out / "table.md").read_text())
    print(f"figures and tables: {out} ({len(paths)} files)")


@app.command()
def plot(
    run_dirs: Annotated[list[Path], typer.Argument(help="results directories (or a reproduce directory)")],
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/plots"),
) -> None:
    """Redraw tables and figures from results files, without training."""
    import json

    from evoac.reproduce import report

    expanded: list[Path] = []
    for run_dir in run_dirs:
        manifest = run_dir / "reproduce.json"
        if manifest.is_file():
            expanded += [run_dir / p for p in json.loads(manifest.read_text())["runs"]]
        else:
            expanded.append(run_dir)
    paths = report(expanded, out)
    print(f"wrote {len(paths)} files to {out}")


@app.command("list")
def list_all() -> None:
    """List algorithms, environments, presets and ES strategies."""
    print("algorithms:")
    for name, entry in ALGORITHMS.items():
        print(f"  {name:<14} {entry.description}")
    print("environments:")
    for env_id, spec in ENV_SPECS.items():
        print(
            f"  {env_id:<14} {spec.description}; horizon {spec.horizon}, first-hit threshold "
            f"{spec.threshold:g}, solve score {spec.solve_score:g}"
        )
    print("presets:")
    for name, entry in ALGORITHMS.items():
        for preset in entry.presets:
            print(f"  {name} --preset {preset:<10} {entry.preset_descriptions.get(preset, '')}")
    print("strategies (--set strategy=NAME):")
    for name, text in STRATEGY_DESCRIPTIONS.items():
        print(f"  {name:<14} {text}")


def main(argv: list[str] | None = None) -> None:
    """Entry point: bad input gives one line on stderr and exit code 2, never a traceback."""
    try:
        app(args=argv, standalone_mode=False)
    except EvoacError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except click_errors.NoArgsIsHelpError:
        sys.exit(0)
    except click_errors.UsageError as err:
        print(f"error: {err.format_message()}", file=sys.stderr)
        sys.exit(2)
    except click_errors.Exit as err:
        sys.exit(err.exit_code)
    except click_errors.Abort:
        print("aborted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
