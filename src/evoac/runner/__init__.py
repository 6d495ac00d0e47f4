"""Train many seeds as one compiled program; the only module that does I/O.

Structure of the compiled chunk (compiled once per run, reused for every chunk):

    shard_map over devices                      (the seeds split evenly; see `split_devices`)
      scan over eval blocks                     (unbatched: one block index for all seeds)
        map over a device's groups of seeds     (one after the other; see `seed_group_size`)
          vmap over the seeds of a group
            scan over `iterations_per_block` iterations of `algorithm.step`
        map over (wider) groups of seeds
          vmap over the seeds of a group
            evaluate the current policy on `eval_episodes` episodes (and confirm a pass on
            `confirm_episodes` fresh ones, where asked)

A block holds `ceil(eval_every / episodes_per_iteration)` iterations, so evaluation happens
every `eval_every` training episodes or at the next iteration boundary after it. Iteration
`i` of a seed uses the key `fold_in(train_key, i)`, so results do not depend on the chunk size
or on the other seeds in the batch. A seed stops training (and spending episodes) once it is
solved (with `early_stop`), or if it diverges; the run ends when no seed is still training.
"""

# ruff: noqa: F401  (while the split goes on, the names of the new modules are re-exported)
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from evoac import analysis
from evoac.config import from_dict, to_dict, validate
from evoac.envs import EnvSpec, EvoacError
from evoac.registry import build_config, candidate_actions, get_entry, variants
from evoac.runner.compile import (
    COMPILATION_CACHE_ENV,
    Trainer,
    compile_ahead,
    enable_compilation_cache,
)
from evoac.runner.history import CURVE_COLUMNS as CURVE_COLUMNS
from evoac.runner.history import ROW_COLUMNS, History, curves_csv, empty_columns
from evoac.runner.plan import (
    EVAL_GROUP_EPISODES,
    GROUP_EPISODES,
    MAX_SEED,
    Plan,
    RunConfig,
    check_seeds,
    seed_group_size,
    split_devices,
)
from evoac.runner.program import Program, SeedCarry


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


def versions() -> dict[str, str]:
    found = {}
    for package in ("evoac", "jax", "jaxlib", "gymnax", "optax", "flax", "evosax"):
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            found[package] = "unknown"
    return found


def prepare_out_dir(out: Path) -> Path:
    """Create `out` (and parents) or raise a one-line error if it cannot be written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe", delete=True):
            pass
    except OSError as err:
        raise EvoacError(f"--out {str(out)!r} is not writable: {err.strerror or err}") from None
    return out


def config_record(run: RunConfig, algo_config: Any) -> dict:
    return {
        "run": to_dict(run),
        "algo_config": to_dict(algo_config),
        "versions": versions(),
    }


def build_summary(
    trainer: Trainer, carries: SeedCarry, history: History, wall: float, compile_s: float
) -> dict:
    spec: EnvSpec = trainer.spec
    host = jax.tree.map(np.asarray, carries)
    per_seed = []
    for s, seed in enumerate(trainer.seeds):
        history.mark_solved(seed, spec.solve_score)
        if host.diverged[s]:
            status = "diverged"
        elif history.solved.get(seed) is not None:
            status = "solved"
        else:
            status = "budget"
        hit = history.first_hit_detail.get(seed, {})
        solve = history.solved_detail.get(seed, {})
        per_seed.append(
            {
                "seed": seed,
                "first_hit_episodes": history.first_hit.get(seed),
                "first_hit_iteration": history.first_hit_iteration.get(seed),
                "first_hit_steps": hit.get("steps"),
                "first_hit_episodes_lower": hit.get("episodes_lower"),
                "first_hit_steps_lower": hit.get("steps_lower"),
                "first_hit_source": hit.get("source"),
                "solved_episodes": history.solved.get(seed),
                "solved_iteration": solve.get("iteration"),
                "solved_steps": solve.get("steps"),
                "final_eval_return": history.final_eval.get(seed),
                "train_episodes": int(host.train_episodes[s]),
                "train_steps": int(host.train_steps[s]),
                "eval_episodes": int(host.eval_episodes[s]),
                "iterations": int(host.iteration[s]),
                "status": status,
                "diverged_iteration": int(host.diverged_iteration[s]) if host.diverged[s] else None,
            }
        )
    first_hits = [p["first_hit_episodes"] for p in per_seed]
    solves = [p["solved_episodes"] for p in per_seed]
    steps_total = int(sum(p["train_steps"] for p in per_seed))
    train_wall = max(wall - compile_s, 1e-9)
    return {
        "algo": trainer.run.algo,
        "env": trainer.run.env_id,
        "preset": trainer.run.preset,
        "variant": candidate_actions(trainer.run.algo, trainer.algo_config),
        "variants": list(variants(trainer.run.algo, trainer.algo_config)),
        "seeds": trainer.seeds,
        "threshold": spec.threshold,
        "solve_score": spec.solve_score,
        "max_episodes": trainer.run.max_episodes,
        "episodes_per_iteration": trainer.episodes_per_iteration,
        "iterations_per_evaluation": trainer.iterations_per_block,
        "episode_sources": list(trainer.episode_sources),
        "per_seed": per_seed,
        "aggregate": {
            "first_hit_episodes": analysis.describe(first_hits),
            "first_hit_iteration": analysis.describe([p["first_hit_iteration"] for p in per_seed]),
            "first_hit_rate": analysis.rate(first_hits),
            "solved_episodes": analysis.describe(solves),
            "solved_rate": analysis.rate(solves),
            "diverged": int(sum(p["status"] == "diverged" for p in per_seed)),
        },
        "wall_time_s": wall,
        "compile_time_s": compile_s,
        "compiled_ahead_s": trainer.compiled_ahead_s,  # compiled before the run, not in its wall
        "confirm_episodes": trainer.confirm_episodes,
        "devices": trainer.num_devices,
        "seed_group": trainer.seed_group,
        "eval_group": trainer.eval_group,
        "train_steps_total": steps_total,
        "eval_episodes_total": int(sum(p["eval_episodes"] for p in per_seed)),
        "steps_per_s": steps_total / train_wall,
    }


def save_results(
    out: Path, trainer: Trainer, carries: SeedCarry, history: History, summary: dict
) -> None:
    policy = jax.vmap(trainer.algorithm.policy_params)(carries.algo_state)
    atomic_write(out / "policy_params.msgpack", serialization.to_bytes(jax.device_get(policy)))
    atomic_write(out / "curves.csv", curves_csv(history, trainer.entry.generational))
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))


# ---- checkpoint and resume ---------------------------------------------------------------
#
# A run directory is written in this order: config.json, then checkpoint.msgpack after every
# chunk (replaced atomically), then policy_params.msgpack, curves.csv and last summary.json.
# So a directory with summary.json is finished, one with a checkpoint continues from it, and
# one with only config.json starts again from the beginning; a kill at any moment leaves one
# of these three states, and resuming replays the missing chunks exactly (iteration keys are
# `fold_in(train_key, iteration)`, block keys `fold_in(eval_key, block)`).

CHECKPOINT_FILE = "checkpoint.msgpack"
CHECKPOINT_FORMAT = "evoac-checkpoint/3"
RUN_FILES = (
    "summary.json",  # first: removing it first means a half-removed run never looks finished
    "config.json",
    CHECKPOINT_FILE,
    "curves.csv",
    "policy_params.msgpack",
    "eval.json",
)


def config_digest(record: dict) -> str:
    """A fingerprint of a run's settings (not of the package versions)."""
    canonical = json.dumps(
        {"run": record.get("run"), "algo_config": record.get("algo_config")}, sort_keys=True
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def _existing_run_files(out: Path) -> list[str]:
    return [name for name in RUN_FILES if (out / name).exists()] if out.is_dir() else []


def _remove_stale_temps(out: Path) -> None:
    """Temporary files of `atomic_write` that a kill left behind."""
    for name in RUN_FILES:
        for tmp in out.glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)


def check_out_dir(out: Path, overwrite: bool = False) -> None:
    """Raise a one-line error, touching nothing, if `out` cannot take a new run.

    An `out` that already holds a run is refused unless `overwrite`.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise EvoacError(f"--out {str(out)!r} is a file; expected a directory")
    found = _existing_run_files(out)
    if found and not overwrite:
        raise EvoacError(
            f"--out {str(out)!r} already holds a run ({found[0]}); use --resume {out} to "
            "continue it, --overwrite to replace it, or another --out"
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
    if not isinstance(record, dict) or not isinstance(record.get("run"), dict):
        raise EvoacError(f"{where}: config.json is corrupt (no 'run' settings)")
    try:
        run = from_dict(RunConfig, record["run"])
        algo_config = from_dict(get_entry(run.algo).config_cls, record.get("algo_config"))
    except EvoacError as err:
        raise EvoacError(f"{where}: config.json is invalid: {err}") from None
    return record, run, algo_config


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


def _to_host(x: Any) -> np.ndarray:
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def save_checkpoint(
    out: Path,
    trainer: Trainer,
    carries: SeedCarry,
    history: History,
    next_block: int,
    digest: str,
    elapsed_s: float,
    compile_s: float,
    resumes: int,
) -> None:
    """Atomically write everything needed to continue the run from `next_block`."""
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
        "leaves": {str(i): _to_host(x) for i, x in enumerate(leaves)},
        "history": json.dumps({name: getattr(history, name) for name in History.PER_SEED}),
        "history_columns": history.columns,
    }
    atomic_write(out / CHECKPOINT_FILE, serialization.msgpack_serialize(payload))


@dataclass
class Checkpoint:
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


def train(
    run: RunConfig,
    algo_config: Any | None = None,
    out: Path | None = None,
    progress: Any = True,
    *,
    overwrite: bool = False,
    resume: bool = False,
) -> dict:
    """Train `run.num_seeds` seeds; write the results into `out` if given; return the summary.

    An `out` holding another run is refused unless `overwrite` (replace it) or `resume`
    (continue it when its settings are these; a finished one is returned as it is).
    Everything is validated before anything is written.
    """
    start = time.perf_counter()
    if algo_config is None:
        algo_config = build_config(run.algo, run.preset)
    validate(algo_config)
    trainer = Trainer(run, algo_config)
    return run_trainer(trainer, out, progress, overwrite=overwrite, resume=resume, start=start)


def run_trainer(
    trainer: Trainer,
    out: Path | None = None,
    progress: Any = True,
    *,
    overwrite: bool = False,
    resume: bool = False,
    start: float | None = None,
) -> dict:
    """`train` for a `Trainer` built by the caller (e.g. a subclass); same arguments."""
    start = time.perf_counter() if start is None else start
    if overwrite and resume:
        raise EvoacError("--overwrite and --resume exclude each other; pick one")
    record = config_record(trainer.run, trainer.algo_config)
    if out is None:
        return _execute(trainer, None, record, progress, start)
    out = Path(out)
    if resume and _existing_run_files(out):
        with lock_run_dir(out, "--out"):
            status = inspect_run(out, label="--out")
            if config_digest(status.record) != config_digest(record):
                raise EvoacError(
                    f"--out {str(out)!r} holds a run with other settings; use --overwrite to "
                    "replace it or another --out"
                )
            if status.finished:
                return status.summary
            return _execute(trainer, out, status.record, progress, start, from_checkpoint=True)
    check_out_dir(out, overwrite)
    prepare_out_dir(out)
    with lock_run_dir(out, "--out"):
        for name in _existing_run_files(out):  # --overwrite: the old run's files, only those
            (out / name).unlink(missing_ok=True)
        _remove_stale_temps(out)
        atomic_write(out / "config.json", json.dumps(record, indent=2))
        return _execute(trainer, out, record, progress, start)


def resume(out: Path, progress: Any = True) -> dict:
    """Continue the run in `out` (its settings come from `out/config.json`) to the end.

    A finished run is left as it is and its summary returned. The results equal those of an
    uninterrupted run, however often and wherever it was stopped.
    """
    start = time.perf_counter()
    status = inspect_run(Path(out))
    if status.finished:
        return status.summary
    with lock_run_dir(status.out, "--resume"):
        status = inspect_run(status.out)  # again, under the lock: it may have ended meanwhile
        if status.finished:
            return status.summary
        trainer = Trainer(status.run, status.algo_config)
        return _execute(trainer, status.out, status.record, progress, start, from_checkpoint=True)


def _execute(
    trainer: Trainer,
    out: Path | None,
    record: dict,
    progress: Any,
    start: float,
    from_checkpoint: bool = False,
) -> dict:
    """Run the chunks from the checkpoint in `out` (if `from_checkpoint`) or from the start."""
    digest = config_digest(record)
    history, carries, next_block = History(), None, 0
    elapsed_before, compile_s, resumes = 0.0, 0.0, 0
    if from_checkpoint:
        checkpoint = load_checkpoint(out, trainer, digest)
        resumes = 1
        if checkpoint is not None:
            carries, history = trainer.place(checkpoint.carries), checkpoint.history
            next_block = checkpoint.next_block
            elapsed_before, compile_s = checkpoint.elapsed_s, checkpoint.compile_s
            resumes = checkpoint.resumes + 1
        _remove_stale_temps(out)

    def pending() -> bool:
        return next_block < trainer.total_blocks and bool(trainer.training_on_host(carries).any())

    compiled = None
    if carries is None:
        carries, compiled, compile_s = trainer.start()
    elif pending():
        compiled, seconds = trainer.compile(carries)
        compile_s += seconds
    with _progress(progress, trainer) as bar:
        if len(history):
            bar.update(trainer, carries, history)

        def record(out_chunk: dict, snapshot: SeedCarry | None, block: int, elapsed: float) -> None:
            history.add_chunk(
                trainer.seeds, out_chunk, trainer.spec.threshold, trainer.episode_sources
            )
            if out is not None:
                save_checkpoint(
                    out, trainer, snapshot, history, block, digest, elapsed, compile_s, resumes
                )
            if snapshot is not None:
                bar.update(trainer, snapshot, history)

        # Each chunk is recorded (history, checkpoint, progress) while the next one runs, so
        # the host's work does not leave the devices idle. The next call donates the carries:
        # the checkpoint and the progress bar read a host copy.
        finished = None
        while compiled is not None and pending():
            carries, out_chunk = compiled(carries, jnp.int32(next_block))
            next_block += trainer.chunk_blocks
            if finished is not None:
                record(*finished)
            snapshot = None
            if out is not None or bar.enabled:
                snapshot = jax.tree.map(lambda x: np.array(_to_host(x)), carries)
            elapsed = elapsed_before + time.perf_counter() - start
            finished = (out_chunk, snapshot, next_block, elapsed)
        if finished is not None:
            record(*finished)
    wall = elapsed_before + time.perf_counter() - start
    summary = build_summary(trainer, carries, history, wall, compile_s)
    summary["resumes"] = resumes
    if out is not None:
        save_results(out, trainer, carries, history, summary)
    return summary


class _progress:
    """A rich progress bar over training episodes (a no-op when disabled).

    `enabled` may be a running `rich.progress.Progress`, to which this run adds its own task
    (how `reproduce` shows one bar per algorithm under the bar of the whole experiment).
    """

    def __init__(self, enabled: Any, trainer: Trainer):
        self.enabled = bool(enabled)
        self.shared = enabled if hasattr(enabled, "add_task") else None
        self.total = trainer.run.max_episodes * trainer.run.num_seeds
        self.label = f"{trainer.run.algo} {trainer.run.env_id}"

    def __enter__(self):
        if self.shared is not None:
            self.progress = self.shared
        elif self.enabled:
            self.progress = make_progress()
            self.progress.start()
        if self.enabled:
            self.task = self.progress.add_task(self.label, total=self.total, stats="compiling")
        return self

    def update(self, trainer: Trainer, carries: SeedCarry, history: History) -> None:
        if not self.enabled:
            return
        episodes = np.asarray(carries.train_episodes)
        solved = int(np.asarray(carries.solved).sum())
        diverged = int(np.asarray(carries.diverged).sum())
        latest = history.latest(len(trainer.seeds) * trainer.iterations_per_block * 2)
        returns = [r["return_mean"] for r in latest.values()] or [float("nan")]
        maxima = [r["return_max"] for r in latest.values()] or [float("nan")]
        hits = sum(v is not None for v in history.first_hit.values())
        n = len(trainer.seeds)
        stats = (
            f"it {int(np.asarray(carries.iteration).max())} · eps {int(episodes.mean())}/seed · "
            f"return mean {np.mean(returns):.1f} max {np.max(maxima):.0f} · "
            f"hit {hits}/{n} · solved {solved}/{n}"
            + (f" · diverged {diverged}" if diverged else "")
        )
        # Seeds that stopped early count as done for the bar.
        done = np.where(~trainer.training_on_host(carries), trainer.run.max_episodes, episodes)
        self.progress.update(self.task, completed=int(done.sum()), stats=stats)

    def __exit__(self, *exc):
        if self.shared is None and self.enabled:
            self.progress.stop()
        return False


def make_progress() -> Any:
    """The rich progress display used by every evoac command."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[stats]}"),
    )
