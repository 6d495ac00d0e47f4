"""The Python API: `train` a run, look at it (`Run`), `save` it, `load_run` it back.

    run = evoac.train("a2c", env="CartPole-v0", seeds=5, max_episodes=300)
    run.summary["aggregate"]["solved_rate"]
    run.curves["eval_return_mean"]          # numpy columns of curves.csv
    run.policy(seed=2)(obs)                 # a greedy action, as `evoac.load_policy` gives
    run.save("runs/a2c")                    # the files `evoac train --out runs/a2c` writes
    evoac.load_run("runs/a2c")

A `Run` is the files of a finished run directory, held in memory: the same bytes whether it
was trained without a directory (`out=None`), into one, or read from one, so saving and
loading are plain copies and everything else is read from those files. `evoac train` is a
caller of `configure` and `train_configured`, so both validate the same way and raise the
same one-line `EvoacError`s.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evoac.algorithms.registry import build_config, default_budget, get_entry, resolve_preset
from evoac.config import FieldError, validate
from evoac.errors import EvoacError
from evoac.policy import PARAMS_FILE, Policy, TrainedRun, trained_run
from evoac.runner import (
    RUN_FILES,
    RunConfig,
    atomic_write,
    check_out_dir,
    empty_columns,
    existing_run_files,
    inspect_run,
    lock_run_dir,
    prepare_out_dir,
    remove_stale_temps,
    settings_of_record,
    train_in_memory,
)
from evoac.runner import train as train_into
from evoac.runner.loggers import LogSettings

RUN_SETTINGS = tuple(f.name for f in dataclasses.fields(RunConfig))
"""`RunConfig` fields; `train`'s other keyword settings are the algorithm's config fields."""
RENAMED = {"env_id": "env", "num_seeds": "seeds"}
"""`RunConfig` fields that `train` takes under another name (as `evoac train`'s flags)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """A finished run: the files of its run directory, in memory.

    `files` maps each file name (config.json, checkpoint.msgpack, policy_params.msgpack,
    curves.csv, summary.json, and eval.json after `evoac eval`) to its contents; `path` is
    the directory it was trained into or loaded from (None: trained in memory only).
    """

    files: Mapping[str, bytes]
    path: Path | None = None

    @functools.cached_property
    def summary(self) -> dict:
        """summary.json: each seed's first hit and solve, the aggregate, timings."""
        return json.loads(self.files["summary.json"])

    @property
    def per_seed(self) -> list[dict]:
        """The per-seed results table: one dict per seed (`summary["per_seed"]`), e.g.
        `pandas.DataFrame(run.per_seed)`."""
        return self.summary["per_seed"]

    @functools.cached_property
    def config(self) -> dict:
        """config.json: the run's settings (`run`), the algorithm's, the package versions."""
        return json.loads(self.files["config.json"])

    @functools.cached_property
    def curves(self) -> dict[str, np.ndarray]:
        """The columns of curves.csv as numpy arrays: one row per seed and iteration, sorted
        by seed then iteration; NaN where a row had no evaluation (confirmation)."""
        reader = csv.reader(io.StringIO(self.files["curves.csv"].decode()))
        header = next(reader)
        cells = list(zip(*reader, strict=True)) or [() for _ in header]
        dtypes = {name: column.dtype for name, column in empty_columns().items()}
        dtypes.setdefault("generation", np.dtype(np.int64))  # the iteration, renamed
        return {
            name: np.array([float(c) if c else np.nan for c in column]).astype(dtypes[name])
            for name, column in zip(header, cells, strict=True)
        }

    @functools.cached_property
    def trained(self) -> TrainedRun:
        """Settings, rebuilt algorithm and every seed's final actor (see `evoac.policy`)."""
        where = "the run" if self.path is None else f"run directory {str(self.path)!r}"
        run, algo_config = settings_of_record(self.config, where)
        return trained_run(run, algo_config, self.files[PARAMS_FILE], self.summary, self.path)

    @property
    def seeds(self) -> list[int]:
        return list(self.summary["seeds"])

    def policy(self, seed: int | None = None, **options: Any) -> Policy:
        """The final policy of `seed` (default: the first) as `evoac.load_policy` gives it: a
        numpy observation in, a greedy action out (`stochastic=True`: sampled with `rng`;
        `TrainedRun.policy`)."""
        return self.trained.policy(seed, **options)

    def save(self, out: str | Path, *, overwrite: bool = False) -> Path:
        """Write the run directory `out` (the files `evoac train --out OUT` writes), so that
        `evoac eval`, `evoac plot`, `load_run` and `load_policy` read it; return its path.

        An `out` that already holds a run is refused unless `overwrite`."""
        out = Path(out)
        check_out_dir(out, overwrite)
        prepare_out_dir(out)
        with lock_run_dir(out, "--out"):
            for name in existing_run_files(out):  # --overwrite: the old run's files, only those
                (out / name).unlink(missing_ok=True)
            remove_stale_temps(out)
            order = [name for name in RUN_FILES if name != "summary.json"] + ["summary.json"]
            for name in order:  # summary.json last: a half-written directory is unfinished
                if name in self.files:
                    atomic_write(out / name, self.files[name])
        return out

    def __repr__(self) -> str:
        s = self.summary
        where = "in memory" if self.path is None else str(self.path)
        return f"Run({s['algo']} on {s['env']}, {len(s['seeds'])} seeds, {where})"


def load_run(run_dir: str | Path) -> Run:
    """The finished run in `run_dir` (written by `evoac train` or `Run.save`); one-line
    `EvoacError`s for a directory that holds no finished run."""
    status = inspect_run(Path(run_dir), label="run directory")
    if not status.finished:
        raise EvoacError(
            f"run directory {str(run_dir)!r} holds an unfinished run; continue it with "
            f"`evoac train --resume {run_dir}`"
        )
    if not (status.out / PARAMS_FILE).exists() or not (status.out / "curves.csv").exists():
        raise EvoacError(f"run directory {str(run_dir)!r} lacks {PARAMS_FILE} or curves.csv")
    files = {name: (status.out / name).read_bytes() for name in existing_run_files(status.out)}
    return Run(files, status.out)


def configure(
    algo: str, run_settings: Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> tuple[RunConfig, Any]:
    """`(RunConfig, algorithm config)` of `algo` from `RunConfig` fields and the algorithm's
    field overrides (strings are parsed, as `--set` gives them), both validated.

    `max_episodes` None (or missing) is the preset's default budget (`registry.default_budget`:
    episodes, or env steps), or none with a step budget (`max_steps`), as in `evoac train`."""
    get_entry(algo)
    settings = dict(run_settings)
    if isinstance(settings.get("num_seeds"), list | tuple):  # seed ids; RunConfig counts them
        settings["seed_ids"] = tuple(settings.pop("num_seeds"))
    env_id = settings.get("env_id", RunConfig.env_id)
    settings["preset"] = resolve_preset(algo, settings.get("preset", RunConfig.preset), env_id)
    if settings.get("max_episodes") is None:  # a step budget alone is not cut by a default one
        episodes, steps = default_budget(algo, settings["preset"], env_id)
        settings["max_episodes"] = 0 if settings.get("max_steps") else episodes
        if not settings.get("max_steps") and not settings["max_episodes"]:
            settings["max_steps"] = steps
    algo_config = build_config(algo, settings["preset"], dict(overrides or {}), env_id)
    return validate(RunConfig(algo=algo, **settings)), algo_config


def train_configured(
    run: RunConfig,
    algo_config: Any,
    out: str | Path | None = None,
    *,
    progress: Any = True,
    overwrite: bool = False,
    log: LogSettings | None = None,
) -> Run:
    """Train `run` with `algo_config` (from `configure`) into `out`, or in memory if None;
    `log`: TensorBoard or W&B logging (`runner.loggers`), into `out` only."""
    if out is None:
        if log is not None:
            log.check(None)  # a one-line error where logging asks for a run directory
        files = train_in_memory(run, algo_config, progress)
        return Run({name: _as_bytes(data) for name, data in files.items()})
    train_into(run, algo_config, out=Path(out), progress=progress, overwrite=overwrite, log=log)
    return load_run(out)


def train(
    algo: str,
    env: str = RunConfig.env_id,
    *,
    seeds: int | Sequence[int] = RunConfig.num_seeds,
    preset: str = RunConfig.preset,
    max_episodes: int | None = None,
    max_steps: int = RunConfig.max_steps,
    out: str | Path | None = None,
    overwrite: bool = False,
    progress: Any = True,
    **settings: Any,
) -> Run:
    """Train `seeds` seeds of `algo` on `env` at once, as `evoac train` does; return the `Run`.

    `seeds` is a count (seeds `seed`, `seed + 1`, ...) or the seed ids themselves (`[0, 5, 9]`).

    `env` is a registered id (`evoac list`, `register_env`) or `package.module:make`.
    `max_episodes` (default: the algorithm's; none with `max_steps` alone) and `max_steps`
    (0: none) are per-seed budgets. `settings` are the other `evoac train` options by their
    field names (`seed` the first seed, `eval_every`, `eval_episodes`, `early_stop`, ...:
    `evoac train --help`) and the algorithm's config fields (`gamma=0.95`, `actor_hidden=(32,)`,
    what `--set` takes), over `preset`. `out` None trains without writing anything (the
    results stay in memory: `Run.save` writes them); a directory gets the files `evoac
    train --out` writes, and one that holds a run is refused unless `overwrite`. `progress`
    shows the progress bar. Bad settings raise a one-line `EvoacError`, before anything runs.
    """
    for field_name, argument in RENAMED.items():
        if field_name in settings:
            raise EvoacError(f"{field_name}= is not a setting of train; use {argument}=")
    run_settings = {name: settings.pop(name) for name in list(settings) if name in RUN_SETTINGS}
    run_settings |= {
        "env_id": env,
        "num_seeds": seeds,
        "preset": preset,
        "max_episodes": max_episodes,
        "max_steps": max_steps,
    }
    try:
        run, algo_config = configure(algo, run_settings, settings)
        return train_configured(run, algo_config, out, progress=progress, overwrite=overwrite)
    except FieldError as err:  # named by train's keywords: seeds=0, not num_seeds=0
        raise EvoacError(err.named(_keyword)) from None


def _keyword(config_cls: type, field: str) -> str:
    """`train`'s keyword for a config field."""
    return RENAMED.get(field, field) if issubclass(config_cls, RunConfig) else field


def _as_bytes(data: bytes | str) -> bytes:
    return data.encode() if isinstance(data, str) else data
