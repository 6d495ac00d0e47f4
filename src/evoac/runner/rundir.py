"""A run directory: its files, written atomically, its lock, its checkpoint, and the checks
that a directory can take a new run or continue the one it holds.

A run directory is written in this order: config.json, then after every chunk
checkpoint.msgpack, curves.csv so far and summary.partial.json (each replaced atomically),
then policy_params.msgpack, the final curves.csv and last summary.json (summary.partial.json
is then removed). So a directory with summary.json is finished, one with a checkpoint
continues from it, and one with only config.json starts again from the beginning; a kill at
any moment leaves one of these three states, and resuming replays the missing chunks exactly
(iteration keys are `fold_in(train_key, iteration)`, block keys `fold_in(eval_key, block)`).
A running or killed run can be read from curves.csv and summary.partial.json meanwhile.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from evoac.algorithms.registry import get_entry
from evoac.config import from_dict, to_dict
from evoac.errors import EvoacError
from evoac.runner.compile import Trainer
from evoac.runner.history import ROW_COLUMNS, CurvesFile, History, empty_columns
from evoac.runner.plan import RunConfig
from evoac.runner.program import SeedCarry

CHECKPOINT_FILE = "checkpoint.msgpack"
CHECKPOINT_FORMAT = "evoac-checkpoint/3"
PARTIAL_SUMMARY_FILE = "summary.partial.json"
"""summary.json of a run so far, rewritten at every checkpoint: `"partial": true`."""
RUN_FILES = (
    "summary.json",  # first: removing it first means a half-removed run never looks finished
    "config.json",
    CHECKPOINT_FILE,
    "curves.csv",
    PARTIAL_SUMMARY_FILE,
    "policy_params.msgpack",
    "eval.json",
)


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write to a temporary file in the same directory, then rename over `path`."""
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; results are for sharing
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def prepare_out_dir(out: Path) -> Path:
    """Create `out` (and parents) or raise a one-line error if it cannot be written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe", delete=True):
            pass
    except OSError as err:
        raise EvoacError(f"--out {str(out)!r} is not writable: {err.strerror or err}") from None
    return out


def versions() -> dict[str, str]:
    """The installed versions of evoac and the packages its results depend on."""
    found = {}
    for package in ("evoac", "jax", "jaxlib", "gymnax", "optax", "flax", "evosax"):
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            found[package] = "unknown"
    return found


def config_record(run: RunConfig, algo_config: Any) -> dict:
    """The contents of config.json: the run's settings, the algorithm's, the versions."""
    return {
        "run": to_dict(run),
        "algo_config": to_dict(algo_config),
        "versions": versions(),
    }


LATER_RUN_FIELDS = {"max_steps": 0, "seed_ids": (), "vector_mode": "sync", "eval_marks": 0}
"""`RunConfig` fields added after runs were first written, and their defaults: at their
default (or empty) they fingerprint as a config.json without them, so that older runs still
resume."""


def config_digest(record: dict) -> str:
    """A fingerprint of a run's settings (not of the package versions); see
    `LATER_RUN_FIELDS`."""
    run = record.get("run")
    if isinstance(run, dict):
        run = {
            k: v
            for k, v in run.items()
            if k not in LATER_RUN_FIELDS or (v and v != LATER_RUN_FIELDS[k])
        }
    canonical = json.dumps({"run": run, "algo_config": record.get("algo_config")}, sort_keys=True)
    return hashlib.sha256(canonical.encode()).hexdigest()


def existing_run_files(out: Path) -> list[str]:
    """The `RUN_FILES` that `out` holds (none if it is not a directory)."""
    return [name for name in RUN_FILES if (out / name).exists()] if out.is_dir() else []


def _stale_temps(out: Path) -> list[Path]:
    return [tmp for name in RUN_FILES for tmp in out.glob(f".{name}.*.tmp")]


def remove_stale_temps(out: Path) -> None:
    """Temporary files of `atomic_write` that a kill left behind."""
    for tmp in _stale_temps(out):
        tmp.unlink(missing_ok=True)


def check_out_dir(out: Path, overwrite: bool = False) -> None:
    """Raise a one-line error, touching nothing, if `out` cannot take a new run.

    An `out` that already holds a run is refused unless `overwrite`; a directory with other
    files and no run is always refused (`overwrite` replaces a run's files, only those).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise EvoacError(f"--out {str(out)!r} is a file; expected a directory")
    found = existing_run_files(out)
    if found and not overwrite:
        raise EvoacError(
            f"--out {str(out)!r} already holds a run ({found[0]}); use --resume {out} to "
            "continue it, --overwrite to replace it, or another --out"
        )
    if not found and out.is_dir():
        others = sorted(set(out.iterdir()) - set(_stale_temps(out)))
        if others:
            raise EvoacError(
                f"--out {str(out)!r} is a directory that holds no evoac run but "
                f"{len(others)} other entr{'y' if len(others) == 1 else 'ies'} (such as "
                f"{others[0].name!r}); give a new or empty directory"
            )


@contextlib.contextmanager
def lock_run_dir(out: Path, label: str = "--out") -> Iterator[None]:
    """Hold an advisory lock on the directory `out`: one evoac process per run directory.

    The kernel drops it when the process ends, however it ends, so a killed run never leaves
    a stale lock behind; no file is created.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no locking
        yield
        return
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EvoacError(
                f"{label} {str(out)!r} is in use by another evoac process; "
                "wait for it to end or stop it first"
            ) from None
        yield
    finally:
        os.close(fd)


@dataclass
class RunStatus:
    """What a run directory holds, read without training anything."""

    out: Path
    record: dict
    run: RunConfig
    algo_config: Any
    summary: dict | None
    """The summary of a finished run, else None."""
    next_block: int | None
    """The block the checkpoint continues from; None when there is no checkpoint yet."""
    total_blocks: int | None

    @property
    def finished(self) -> bool:
        return self.summary is not None


def read_run_config(out: Path, label: str = "--resume") -> tuple[dict, RunConfig, Any]:
    """`(record, run, algo_config)` from `out/config.json`; one-line errors name `label`."""
    out = Path(out)
    where = f"{label} {str(out)!r}"
    if not out.exists():
        raise EvoacError(f"{where}: no such directory; expected a run directory of evoac train")
    if not out.is_dir():
        raise EvoacError(f"{where} is not a directory; expected a run directory of evoac train")
    path = out / "config.json"
    if not path.exists():
        raise EvoacError(f"{where} is not an evoac run directory (no config.json)")
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EvoacError(f"{where}: config.json is corrupt ({err})") from None
    return (record, *settings_of_record(record, where))


def settings_of_record(record: Any, where: str) -> tuple[RunConfig, Any]:
    """`(run, algo_config)` of a config.json's contents; one-line errors start with `where`."""
    if not isinstance(record, dict) or not isinstance(record.get("run"), dict):
        raise EvoacError(f"{where}: config.json is corrupt (no 'run' settings)")
    try:
        run = from_dict(RunConfig, record["run"])
        algo_config = from_dict(get_entry(run.algo).config_cls, record.get("algo_config"))
    except EvoacError as err:
        raise EvoacError(f"{where}: config.json is invalid: {err}") from None
    return run, algo_config


def _read_checkpoint(out: Path, label: str) -> dict | None:
    path = out / CHECKPOINT_FILE
    if not path.exists():
        return None
    where = f"{label} {str(out)!r}: {CHECKPOINT_FILE} is corrupt"
    hint = "; delete it to restart the run from the beginning"
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as err:  # msgpack raises several unrelated types on bad input
        raise EvoacError(f"{where} ({type(err).__name__}){hint}") from None
    keys = {"digest", "next_block", "total_blocks", "leaves", "history", "history_columns"}
    if not isinstance(payload, dict) or "format" not in payload:
        raise EvoacError(f"{where} (missing fields){hint}")
    if payload["format"] != CHECKPOINT_FORMAT:
        found = payload["format"]
        raise EvoacError(f"{where} (format {found!r}, expected {CHECKPOINT_FORMAT}){hint}")
    if not keys <= set(payload):
        raise EvoacError(f"{where} (missing fields){hint}")
    return payload


def inspect_run(out: Path, label: str = "--resume") -> RunStatus:
    """Read and check a run directory (config, checkpoint header, summary) without training."""
    out = Path(out)
    record, run, algo_config = read_run_config(out, label)
    summary = None
    if (out / "summary.json").exists():
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            raise EvoacError(
                f"{label} {str(out)!r}: summary.json is corrupt; delete it to rebuild the "
                "results from the checkpoint"
            ) from None
    payload = _read_checkpoint(out, label)
    if payload is not None and payload["digest"] != config_digest(record):
        raise EvoacError(
            f"{label} {str(out)!r}: {CHECKPOINT_FILE} belongs to other settings than config.json"
        )
    return RunStatus(
        out=out,
        record=record,
        run=run,
        algo_config=algo_config,
        summary=summary,
        next_block=None if payload is None else int(payload["next_block"]),
        total_blocks=None if payload is None else int(payload["total_blocks"]),
    )


def to_host(x: Any) -> np.ndarray:
    """A leaf of the carries as a host array (a PRNG key as its key data)."""
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def save_checkpoint(out: Path, *state: Any) -> None:
    """Atomically write everything needed to continue the run: `checkpoint_bytes(*state)`."""
    atomic_write(out / CHECKPOINT_FILE, checkpoint_bytes(*state))


def checkpoint_bytes(
    trainer: Trainer,
    carries: SeedCarry,
    history: History,
    next_block: int,
    digest: str,
    elapsed_s: float,
    compile_s: float,
    resumes: int,
) -> bytes:
    """The contents of checkpoint.msgpack (see `save_checkpoint`)."""
    leaves = jax.tree.leaves(carries)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "digest": digest,
        "seeds": list(trainer.seeds),
        "next_block": int(next_block),
        "total_blocks": int(trainer.total_blocks),
        "elapsed_s": float(elapsed_s),
        "compile_s": float(compile_s),
        "resumes": int(resumes),
        "leaves": {str(i): to_host(x) for i, x in enumerate(leaves)},
        "history": json.dumps({name: getattr(history, name) for name in History.PER_SEED}),
        "history_columns": history.columns,
    }
    return serialization.msgpack_serialize(payload)


@dataclass
class Checkpoint:
    """What a checkpoint holds: the state of the run when `next_block` is to run next."""

    carries: SeedCarry
    history: History
    next_block: int
    elapsed_s: float
    compile_s: float
    resumes: int


def load_checkpoint(
    out: Path, trainer: Trainer, digest: str, label: str = "--resume"
) -> Checkpoint | None:
    """The checkpoint in `out` checked against `trainer`'s state layout; None if there is none."""
    payload = _read_checkpoint(out, label)
    if payload is None:
        return None
    where = f"{label} {str(out)!r}: {CHECKPOINT_FILE}"
    if payload["digest"] != digest:
        raise EvoacError(f"{where} belongs to other settings than config.json")
    seeds = jnp.asarray(trainer.seeds, dtype=jnp.uint32)
    template, treedef = jax.tree.flatten(jax.eval_shape(jax.vmap(trainer.init_carry), seeds))
    stored = payload["leaves"]
    if not isinstance(stored, dict) or len(stored) != len(template):
        raise EvoacError(f"{where} does not match this algorithm's state; delete it to restart")
    leaves = []
    for i, spec in enumerate(template):
        value = stored.get(str(i))
        is_key = jnp.issubdtype(spec.dtype, jax.dtypes.prng_key)
        expected_dtype = None if is_key else np.dtype(spec.dtype)
        if not isinstance(value, np.ndarray) or (
            not is_key and (value.shape != spec.shape or value.dtype != expected_dtype)
        ):
            raise EvoacError(f"{where} does not match this algorithm's state; delete it to restart")
        leaves.append(jax.random.wrap_key_data(value) if is_key else jnp.asarray(value))
    try:
        fields = json.loads(payload["history"])
        columns = payload["history_columns"]
        if set(fields) != set(History.PER_SEED) or set(columns) != set(ROW_COLUMNS):
            raise ValueError("history fields")
        lengths = {len(np.asarray(columns[name])) for name in ROW_COLUMNS}
        if len(lengths) != 1:
            raise ValueError("history columns")
        empty = empty_columns()
        # JSON turns the int seed keys of the per-seed dicts into strings.
        history = History(
            columns={name: np.asarray(columns[name], empty[name].dtype) for name in ROW_COLUMNS},
            **{name: {int(k): v for k, v in fields[name].items()} for name in History.PER_SEED},
        )
        next_block = int(payload["next_block"])
    except (TypeError, ValueError, AttributeError, KeyError):
        raise EvoacError(f"{where} is corrupt (history); delete it to restart") from None
    return Checkpoint(
        carries=jax.tree.unflatten(treedef, leaves),
        history=history,
        next_block=next_block,
        elapsed_s=float(payload.get("elapsed_s", 0.0)),
        compile_s=float(payload.get("compile_s", 0.0)),
        resumes=int(payload.get("resumes", 0)),
    )


def save_progress(out: Path, curves: CurvesFile, history: History, partial: dict) -> None:
    """Write what a running run has so far: curves.csv and summary.partial.json."""
    atomic_write(out / "curves.csv", curves.text(history))
    atomic_write(out / PARTIAL_SUMMARY_FILE, json.dumps(partial, indent=2))


def save_results(
    out: Path,
    trainer: Trainer,
    carries: SeedCarry,
    history: History,
    summary: dict,
    curves: CurvesFile | None = None,
) -> None:
    """Write the results of a finished run: policy_params.msgpack, curves.csv, summary.json.

    `curves` is the `CurvesFile` the run kept (its rows already formatted), if any."""
    for name, data in result_files(trainer, carries, history, summary, curves).items():
        atomic_write(out / name, data)
    (out / PARTIAL_SUMMARY_FILE).unlink(missing_ok=True)


def result_files(
    trainer: Trainer,
    carries: SeedCarry,
    history: History,
    summary: dict,
    curves: CurvesFile | None = None,
) -> dict[str, bytes | str]:
    """The results files of a finished run and their contents, in the order they are written
    (summary.json last: its presence marks a finished run)."""
    policy = jax.vmap(trainer.algorithm.policy_params)(carries.algo_state)
    curves = curves or CurvesFile(trainer.entry.generational)
    return {
        "policy_params.msgpack": serialization.to_bytes(jax.device_get(policy)),
        "curves.csv": curves.text(history),
        "summary.json": json.dumps(summary, indent=2),
    }
