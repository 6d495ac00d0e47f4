"""Command-line interface: `evoac train | eval | render | list` and the commands others add.

Importing this module loads no JAX: `main` first sets JAX up (`evoac.configure_jax`: CPU
devices, XLA flags), then builds the commands, whose modules start JAX's backend.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import sys
import textwrap
import typing
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer

try:  # recent typer vendors click: its exceptions, not a click installed beside it (by wandb)
    from typer._click import exceptions as click_errors
    from typer.exceptions import Abort, Exit
except ImportError:  # older typer depends on click
    from click import exceptions as click_errors
    from click.exceptions import Abort, Exit

from evoac.jax_setup import configure_jax

RUN_FLAGS = {"env_id": "--env", "num_seeds": "--seeds", "seed_ids": "--seeds"}
"""`evoac train` options named otherwise than their `RunConfig` field."""
NO_OPTION = ("algo", "seed_ids")
"""`RunConfig` fields with no option of their own: the ALGO argument; --seeds gives both a
count (`num_seeds`) and a list (`seed_ids`)."""
SEEDS_HELP = "; or a comma-separated list of seeds (0,5,9; one seed: 5,)"
KEYWORD = inspect.Parameter.KEYWORD_ONLY


def flag_name(config_cls: type, field: str) -> str:
    """How `evoac train` names a config field: `--seeds` for `RunConfig.num_seeds`, `--set
    gamma` for an algorithm's `gamma`. Errors about fields (`config.FieldError`) name these."""
    from evoac.runner import RunConfig

    if issubclass(config_cls, RunConfig):
        return RUN_FLAGS.get(field, "--" + field.replace("_", "-"))
    return f"--set {field}"


def _shown(value: Any) -> str:
    """A value as it is typed on the command line: `0,5,9`, `tanh`."""
    if isinstance(value, tuple | list):
        return ",".join(map(str, value))
    return str(value)


@functools.cache
def build_app() -> typer.Typer:
    """The `evoac` commands. Imports the registry, so JAX starts: `configure_jax` comes first."""
    from evoac.cli.results import plot, reproduce
    from evoac.cli.sweep import sweep as sweep_command

    app = typer.Typer(
        add_completion=False,
        no_args_is_help=True,
        rich_markup_mode=None,
        help="evoac: hybrid evolution strategies + actor-critic RL in JAX.",
    )
    app.callback()(_version_option)
    app.command(epilog=_config_fields_help(), context_settings={"max_content_width": 110})(
        _with_run_options(train)
    )
    app.command()(reproduce)
    app.command(context_settings={"max_content_width": 110})(_with_run_options(sweep_command))
    app.command()(plot)
    app.command("list")(list_all)
    app.command("eval")(eval_run)
    app.command()(render)
    return app


def _print_version(value: bool) -> None:
    if value:
        import evoac

        print(f"evoac {evoac.__version__}")
        raise typer.Exit()


def _version_option(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_print_version, is_eager=True, help="print the version and exit"
        ),
    ] = False,
) -> None:
    """Options before the command: `evoac --version`."""


def _config_fields_help() -> str:
    """The fields of every algorithm's config, for `--set`, from their declared docs."""
    from evoac.algorithms.registry import ALGORITHMS
    from evoac.config import field_help

    lines = ["Fields for --set field=value, per algorithm (choices, default in brackets):"]
    seen: dict[type, str] = {}
    for name, entry in ALGORITHMS.items():
        if entry.config_cls in seen:
            lines.append(f"\n\b\n{name}: same fields as {seen[entry.config_cls]}")
            continue
        seen[entry.config_cls] = name
        lines.append(f"\n\b\n{name}:")
        for field_name, text, default, choices in field_help(entry.config_cls):
            lines += _field_lines(field_name, f"{text} [{default}]", choices)
    return "\n".join(lines)


def _field_lines(name: str, text: str, choices: tuple | None) -> list[str]:
    """`name [a|b]` and its text in two columns; a long list of choices wraps at its bars."""
    head = f"{name} [{'|'.join(map(str, choices))}]" if choices else name
    if len(head) <= 22:
        return [f"  {head:<22} {text}"]
    heads = textwrap.wrap(head.replace("|", "| "), 104, subsequent_indent="  ")
    return [f"  {line.replace('| ', '|')}" for line in heads] + [f"  {'':<22} {text}"]


def _with_run_options(command: typing.Callable) -> typing.Callable:
    """`command(ctx, algo, ..., **run)` with an option per `RunConfig` field (but `algo`) after
    ALGO, from the field's help, default and allowed values; typer passes them in `run`."""
    from evoac.runner import RunConfig

    hints = typing.get_type_hints(RunConfig)
    options = []
    for field in dataclasses.fields(RunConfig):
        if field.name in NO_OPTION:
            continue
        hint, default, text = hints[field.name], field.default, field.metadata["help"]
        if field.name == "max_episodes":  # None: the algorithm's own budget
            text = f"{text} [the algorithm's default; none with --max-steps]"
            hint, default = hint | None, None
        choices = field.metadata.get("choices")
        metavar = f"[{'|'.join(map(str, choices))}]" if choices else None
        if field.name == "num_seeds":  # a count or a list: parsed by the callback
            text, hint, default, metavar = text + SEEDS_HELP, str, str(default), "<int|list>"
        flags = [RUN_FLAGS[field.name]] if field.name in RUN_FLAGS else []
        info = typer.Option(*flags, help=text, metavar=metavar, callback=_check_run_option)
        options.append(
            inspect.Parameter(
                field.name, KEYWORD, default=default, annotation=Annotated[hint, info]
            )
        )
    ctx, algo, *rest = inspect.signature(command, eval_str=True).parameters.values()
    rest = [p.replace(kind=KEYWORD) for p in rest if p.kind is not p.VAR_KEYWORD]

    @functools.wraps(command)
    def with_options(**kwargs: Any) -> None:
        command(**kwargs)

    with_options.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [ctx.replace(kind=KEYWORD), algo.replace(kind=KEYWORD), *options, *rest]
    )
    return with_options


def _check_run_option(param: typer.CallbackParam, value: Any) -> Any:
    """A `RunConfig` option's value checked against its field's range and choices (a
    `FieldError`, which `main` words with the flag); --seeds parsed to a count or a list."""
    from evoac.config import check_field
    from evoac.runner import RunConfig
    from evoac.runner.plan import parse_seeds

    if param.name == "num_seeds":
        value = parse_seeds(value)
        check_field(RunConfig, "seed_ids" if isinstance(value, tuple) else "num_seeds", value)
    elif value is not None:
        check_field(RunConfig, param.name, value)
    return value


def train(
    ctx: typer.Context,
    algo: Annotated[
        str | None, typer.Argument(help="algorithm name (see `evoac list`); not with --resume")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="results directory [runs/ALGO-ENV-TIME]")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override a config field: field=value")
    ] = None,
    strategy: Annotated[
        str | None, typer.Option(help="ES strategy, same as --set strategy=NAME (see `evoac list`)")
    ] = None,
    num_envs: Annotated[
        int | None,
        typer.Option(
            help="environments each seed steps side by side (a gymnasium/ID env: copies on the "
            "host): --set of the field the algorithm's config names for it (a rollout's envs, or "
            "an episodic update's episodes); refused where a population sets them"
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            metavar="DIR", help="continue the run in DIR (killed or not); settings from its config"
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="replace the run already in --out")] = False,
    batch: Annotated[
        str | None,
        typer.Option(metavar="FIELD=a,b,c", help="a run per value (OUT/FIELD=value), one program"),
    ] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
    log: Annotated[
        str | None,
        typer.Option(
            metavar="tensorboard|wandb",
            help="also log per-iteration metrics to OUT/tensorboard or OUT/wandb (both: "
            "comma-separated; extra log); --resume logs on as the run did",
        ),
    ] = None,
    log_per_seed: Annotated[
        bool, typer.Option(help="with --log: every seed's metrics too, not only over seeds")
    ] = False,
    **run: Any,
) -> None:
    """Train SEEDS seeds of ALGO at once and write the results directory.

    The run checkpoints after every chunk; `evoac train --resume DIR` continues it after a
    crash or kill and ends with exactly the results of an uninterrupted run.
    """
    from evoac.algorithms.registry import get_entry
    from evoac.api import configure, train_configured
    from evoac.config import parse_set_args
    from evoac.errors import EvoacError
    from evoac.runner.loggers import LogSettings

    if resume is not None:
        _resume(ctx, resume, quiet)
        return
    if algo is None:
        raise EvoacError("missing ALGO: name an algorithm (see `evoac list`) or give --resume DIR")
    get_entry(algo)
    overrides = parse_set_args(set_ or [])
    if strategy is not None:
        if algo not in _strategy_algorithms():
            raise EvoacError(
                f"{algo} has no ES strategy; --strategy applies to "
                f"{', '.join(_strategy_algorithms())}"
            )
        overrides["strategy"] = strategy
    run_config, config = configure(algo, run, overrides)
    if num_envs is not None:
        # The config names the field, as its settings (a2c's mode) decide it.
        field_name = getattr(config, "num_envs_field", None)
        if field_name is None:
            raise EvoacError(
                f"--num-envs applies to the algorithms that step envs side by side "
                f"({', '.join(_num_envs_algorithms())}); {algo}'s episodes side by side follow "
                "from its population"
            )
        if num_envs < 1:
            raise EvoacError(f"--num-envs={num_envs} is out of range; expected >= 1")
        run_config, config = configure(algo, run, overrides | {field_name: num_envs})
    if out is None:
        out = Path("runs") / f"{algo}-{_path_safe(run['env_id'])}-{datetime.now():%Y%m%d-%H%M%S}"
    if batch is not None:
        from evoac.runner.batched import train_batch_option

        if overwrite or log:
            raise EvoacError("--batch takes neither --overwrite nor --log; drop them")
        for trial_out, summary in train_batch_option(run_config, config, batch, out, not quiet):
            _print_summary(summary, trial_out)
        return
    with _resume_hint_on_ctrl_c(out):
        result = train_configured(
            run_config,
            config,
            out,
            progress=not quiet,
            overwrite=overwrite,
            log=LogSettings.parse(log, log_per_seed),
        )
    if run_config.preset not in (run["preset"], "paper"):  # after the run: bad input stays 1 line
        print(_preset_note(algo, run["preset"], run_config.preset, run_config.env_id))
    _print_summary(result.summary, out)


def _preset_note(algo: str, asked: str, preset: str, env_id: str) -> str:
    """What a run that named no preset (or `paper`, which `algo` lacks) trained with."""
    head = f"{algo} has no paper preset: " if asked == "paper" else ""
    return (
        f"{head}trained with preset {preset}, {algo}'s for {env_id} (benchmarks/zoo.md; "
        "--preset NAME for another, `evoac list`)"
    )


def _path_safe(env_id: str) -> str:
    """An env id as one directory name (`package.module:make`, `gymnasium/ID`)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in env_id)


@contextlib.contextmanager
def _resume_hint_on_ctrl_c(run_dir: Path) -> typing.Iterator[None]:
    """Ctrl-C ends the process (exit 130) with how to continue the run in `run_dir`."""
    try:
        yield
    except KeyboardInterrupt:
        if (run_dir / "config.json").is_file():
            print(
                f"interrupted; continue training with evoac train --resume {run_dir}",
                file=sys.stderr,
            )
        else:
            print("interrupted before the run started; nothing was written", file=sys.stderr)
        sys.exit(130)


def _resume(ctx: typer.Context, run_dir: Path, quiet: bool) -> None:
    """`evoac train --resume DIR`: the settings come from DIR, so no others may be given."""
    from evoac.errors import EvoacError
    from evoac.runner import inspect_run, versions
    from evoac.runner import resume as resume_run

    given = [
        param.opts[0] if param.param_type_name == "option" else (param.name or "").upper()
        for param in ctx.command.params
        if param.name not in ("resume", "quiet")
        and ctx.get_parameter_source(param.name).name != "DEFAULT"
    ]
    if given:
        raise EvoacError(
            f"--resume takes every setting from {str(run_dir / 'config.json')!r}; "
            f"drop {', '.join(given)} (allowed with it: --quiet)"
        )
    status = inspect_run(run_dir)
    if status.finished:
        print(f"{run_dir}: the run is already finished; nothing to do")
        _print_summary(status.summary, run_dir)
        return
    if status.next_block is None:
        print(f"resuming {run_dir}: no checkpoint yet, so training starts from the beginning")
    else:
        most = "at most " if status.run.max_steps else ""  # a step budget: a bound
        print(
            f"resuming {run_dir} from its checkpoint "
            f"(evaluation block {status.next_block} of {most}{status.total_blocks})"
        )
    recorded = status.record.get("versions", {})
    now = versions()
    changed = [f"{k} {v} -> {now[k]}" for k, v in recorded.items() if now.get(k, v) != v]
    if changed:
        print(
            f"warning: package versions changed ({', '.join(changed)}); the resumed part may "
            "differ in the last digits from an uninterrupted run",
            file=sys.stderr,
        )
    with _resume_hint_on_ctrl_c(run_dir):
        summary = resume_run(run_dir, progress=not quiet)
    _print_summary(summary, run_dir)


def _print_summary(summary: dict, out: Path) -> None:
    from evoac.runner.summary import summary_lines

    for line in summary_lines(summary):
        print(line)
    print(f"results: {out}")


STOCHASTIC_HELP = "sample actions instead of the greedy one (argmax or the mean)"


def _strategy_algorithms() -> list[str]:
    """The algorithms whose config has a `strategy` field."""
    from evoac.algorithms.registry import ALGORITHMS

    return [
        name
        for name, entry in ALGORITHMS.items()
        if "strategy" in {field.name for field in dataclasses.fields(entry.config_cls)}
    ]


def _num_envs_algorithms() -> list[str]:
    """The algorithms whose config names the field `--num-envs` sets (`num_envs_field`)."""
    from evoac.algorithms.registry import ALGORITHMS

    return [
        name for name, entry in ALGORITHMS.items() if hasattr(entry.config_cls, "num_envs_field")
    ]


def list_all() -> None:
    """List algorithms, environments, presets and ES strategies."""
    from evoac.algorithms.registry import ALGORITHMS
    from evoac.algorithms.strategies import STRATEGY_DESCRIPTIONS
    from evoac.envs import brax
    from evoac.envs.specs import ENV_SPECS

    entries = ALGORITHMS.items()
    _print_table("algorithms:", [(name, entry.description) for name, entry in entries])
    missing = "" if brax.brax_installed() else f"; brax/ needs {brax.INSTALL_HINT}"
    _print_table(
        f"environments (brax/NAME@BACKEND: on Brax's {', '.join(brax.BACKENDS[1:-1])} or "
        f"{brax.BACKENDS[-1]} "
        f"physics{missing}):",
        [
            (
                env_id,
                f"{spec.description}; horizon {spec.horizon}, first-hit threshold "
                f"{spec.threshold:g}, solve score {spec.solve_score:g}",
            )
            for env_id, spec in ENV_SPECS.items()
        ],
    )
    _print_table(
        "presets (evoac/algorithms/presets/ALGO.toml; an entry per env where the values differ):",
        [
            (f"{name} --preset {preset}{_env_label(env_entry.envs)}", env_entry.describe())
            for name, entry in entries
            for preset, by_env in entry.presets.items()
            for key, env_entry in by_env.items()
            if key == env_entry.envs[0]  # an entry serving several envs, once
        ],
    )
    _print_table(
        "default presets (a run naming no --preset; benchmarks/zoo.md):",
        [(name, _default_presets(name)) for name in ALGORITHMS],
    )
    _print_table(
        f"strategies (--strategy NAME, for {', '.join(_strategy_algorithms())}):",
        list(STRATEGY_DESCRIPTIONS.items()),
    )


def _env_label(envs: tuple[str, ...]) -> str:
    return "" if envs == ("*",) else f" ({', '.join(envs)})"


def _default_presets(algo: str) -> str:
    """`preset on ENV, ENV; ...; preset elsewhere`: what `algo` trains with by default."""
    from evoac.algorithms.registry import get_entry

    defaults = get_entry(algo).book.defaults
    envs: dict[str, list[str]] = {}
    for key, preset in defaults.items():
        if key != "*":
            envs.setdefault(preset, []).append(key)
    shown = [f"{preset} on {', '.join(ids)}" for preset, ids in envs.items()]
    return "; ".join([*shown, f"{defaults['*']} elsewhere"])


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    """`title`, then `name  text` rows with the names padded to the longest one."""
    print(title)
    width = max((len(name) for name, _ in rows), default=0)
    for name, text in rows:
        print(f"  {name:<{width}}  {text}".rstrip())


def eval_run(
    run_dir: Annotated[Path, typer.Argument(help="results directory of `evoac train`")],
    episodes: Annotated[int, typer.Option(help="episodes per seed")] = 100,
    backend: Annotated[
        str, typer.Option(help="gymnasium (the real Gymnasium env of the same id) or gymnax")
    ] = "gymnasium",
    stochastic: Annotated[bool, typer.Option(help=STOCHASTIC_HELP)] = False,
    eval_seed: Annotated[int, typer.Option(help="seed of the evaluation episodes")] = 0,
) -> None:
    """Score every seed's final policy; print the returns and write RUN_DIR/eval.json."""
    from evoac.interop import evaluate_run, format_evaluation

    result = evaluate_run(
        run_dir, episodes=episodes, backend=backend, stochastic=stochastic, eval_seed=eval_seed
    )
    print(format_evaluation(result))
    print(f"written: {run_dir / 'eval.json'}")


def render(
    run_dir: Annotated[Path, typer.Argument(help="results directory of `evoac train`")],
    out: Annotated[Path, typer.Option(help="GIF file to write")],
    seed: Annotated[int | None, typer.Option(help="which seed's policy [the run's first]")] = None,
    episode_seed: Annotated[int, typer.Option(help="seed of the episode's start state")] = 0,
    stochastic: Annotated[bool, typer.Option(help=STOCHASTIC_HELP)] = False,
    fps: Annotated[int, typer.Option(help="frames per second of the GIF")] = 30,
) -> None:
    """Record one episode of a trained policy in Gymnasium (rgb_array) as a GIF.

    Needs pygame and pillow, the `render` extra: pip install 'evoac[render]' (in a clone:
    pip install -e '.[render]').
    """
    from evoac.interop import render_episode

    info = render_episode(
        run_dir, out, seed=seed, episode_seed=episode_seed, stochastic=stochastic, fps=fps
    )
    print(
        f"{info['env']} seed {info['seed']}: return {info['return']:g} in {info['steps']} steps; "
        f"{info['frames']} frames written to {info['path']}"
    )


TYPE_NAMES = {int: "integer", float: "number", bool: "boolean"}
TYPE_NAMES |= {"integer": "integer", "float": "number", "boolean": "boolean"}  # click's names


def _bad_parameter_message(err: Exception, argv: list[str] | None) -> str:
    """Click's message for a badly typed value, worded like a `FieldError`: `--episodes=x is
    not a valid integer`."""
    args = sys.argv[1:] if argv is None else argv
    param = getattr(err, "param", None)
    message = err.format_message().splitlines()[0]
    if message.startswith("Invalid value for") and ": " in message:
        message = message.split(": ", 1)[1]
    # typer keeps the declared type in `type_descriptor`; the click-based releases in `type`
    hint = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    declared = [hint, *typing.get_args(hint), getattr(getattr(param, "type", None), "name", "")]
    type_name = next((TYPE_NAMES[t] for t in declared if t in TYPE_NAMES), None)
    message = f"is not a valid {type_name}" if type_name else f"is not allowed: {message}"
    for flag in getattr(param, "opts", []):
        for i, arg in enumerate(args):
            if arg == flag and i + 1 < len(args):
                return f"{flag}={args[i + 1]} {message}"
            if arg.startswith(flag + "="):
                return f"{flag}={arg.split('=', 1)[1]} {message}"
    return message


def main(argv: list[str] | None = None) -> None:
    """Entry point of `evoac`: sets JAX up (`configure_jax`), then runs the command.

    Bad input gives one line on stderr and exit code 2, never a traceback.
    """
    configure_jax()
    from evoac.config import FieldError
    from evoac.errors import EvoacError

    try:
        code = build_app()(args=argv, standalone_mode=False)
    except FieldError as err:
        print(f"error: {err.named(flag_name, _shown)}", file=sys.stderr)
        sys.exit(2)
    except EvoacError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except click_errors.NoArgsIsHelpError as err:  # plain `evoac`: the help, not silence
        print(err.format_message())
        sys.exit(0)
    except click_errors.BadParameter as err:
        print(f"error: {_bad_parameter_message(err, argv)}", file=sys.stderr)
        sys.exit(2)
    except click_errors.UsageError as err:
        print(f"error: {err.format_message()}", file=sys.stderr)
        sys.exit(2)
    except Exit as err:
        sys.exit(err.exit_code)
    except Abort:
        print("aborted", file=sys.stderr)
        sys.exit(130)
    # Without standalone mode, typer returns exit codes (Ctrl-C: 130) instead of exiting.
    if isinstance(code, int) and not isinstance(code, bool) and code:
        if code == 130:  # `train` exits itself, naming its run directory
            print("interrupted", file=sys.stderr)
        sys.exit(code)
