"""Running a trainer from start (or checkpoint) to results: `train`, `run_trainer`, `resume`,
and `train_in_memory` (no run directory)."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evoac.algorithms.registry import build_config, resolve_preset
from evoac.config import validate
from evoac.errors import EvoacError
from evoac.runner import rundir
from evoac.runner.compile import Trainer
from evoac.runner.history import CurvesFile, History
from evoac.runner.loggers import LogSettings, RunLogger
from evoac.runner.plan import RunConfig
from evoac.runner.program import SeedCarry
from evoac.runner.progress import RunProgress
from evoac.runner.summary import build_summary

StopRule = Callable[[History], bool]
"""`train`'s `stop_when`: the run's history so far -> whether to end the run now."""


def train(
    run: RunConfig,
    algo_config: Any | None = None,
    out: Path | None = None,
    progress: Any = True,
    *,
    overwrite: bool = False,
    resume: bool = False,
    log: LogSettings | None = None,
    stop_when: StopRule | None = None,
) -> dict:
    """Train `run.num_seeds` seeds; write the results into `out` if given; return the summary.

    An `out` holding another run is refused unless `overwrite` (replace it) or `resume`
    (continue it when its settings are these; a finished one is returned as it is). `log`
    also writes per-iteration metrics to TensorBoard or W&B (`runner.loggers`) in `out`.
    `stop_when(history)`, asked after each chunk is recorded, ends the run there when true (a
    tuner's pruner): the run is left unfinished (checkpoint and summary.partial.json, no
    summary.json) and its partial summary returned, `"stopped": true`.
    Everything is validated before anything is written.
    """
    start = time.perf_counter()
    trainer = _trainer(run, algo_config)
    return run_trainer(
        trainer,
        out,
        progress,
        overwrite=overwrite,
        resume=resume,
        start=start,
        log=log,
        stop_when=stop_when,
    )


def _trainer(run: RunConfig, algo_config: Any | None) -> Trainer:
    # The preset on record is the one trained: ppo's `paper` is its env's own.
    run = dataclasses.replace(run, preset=resolve_preset(run.algo, run.preset, run.env_id))
    if algo_config is None:
        algo_config = build_config(run.algo, run.preset, env_id=run.env_id)
    return Trainer(run, validate(algo_config))


def train_in_memory(
    run: RunConfig, algo_config: Any | None = None, progress: Any = True
) -> dict[str, bytes | str]:
    """`train` with no run directory: the files a run directory would hold when finished
    (config.json, checkpoint.msgpack, policy_params.msgpack, curves.csv, summary.json, in the
    order they are written), kept in memory. Nothing is written."""
    start = time.perf_counter()
    trainer = _trainer(run, algo_config)
    record = rundir.config_record(trainer.run, trainer.algo_config)
    files: dict[str, bytes | str] = {"config.json": json.dumps(record, indent=2)}
    _execute(trainer, None, record, progress, start, files=files)
    return files


def run_trainer(
    trainer: Trainer,
    out: Path | None = None,
    progress: Any = True,
    *,
    overwrite: bool = False,
    resume: bool = False,
    start: float | None = None,
    log: LogSettings | None = None,
    stop_when: StopRule | None = None,
) -> dict:
    """`train` for a `Trainer` built by the caller (e.g. a subclass); same arguments."""
    start = time.perf_counter() if start is None else start
    if overwrite and resume:
        raise EvoacError("--overwrite and --resume exclude each other; pick one")
    record = rundir.config_record(trainer.run, trainer.algo_config)
    if log is not None and log.backends:
        log.check(out)
        record["logging"] = log.to_record()  # so that --resume logs on (not a setting)
    if out is None:
        return _execute(trainer, None, record, progress, start, stop_when=stop_when)
    out = Path(out)
    if resume and rundir.existing_run_files(out):
        with rundir.lock_run_dir(out, "--out"):
            status = rundir.inspect_run(out, label="--out")
            if rundir.config_digest(status.record) != rundir.config_digest(record):
                raise EvoacError(
                    f"--out {str(out)!r} holds a run with other settings; use --overwrite to "
                    "replace it or another --out"
                )
            if status.finished:
                return status.summary
            kept = status.record | {k: v for k, v in record.items() if k == "logging"}
            return _execute(
                trainer, out, kept, progress, start, from_checkpoint=True, stop_when=stop_when
            )
    rundir.check_out_dir(out, overwrite)
    rundir.prepare_out_dir(out)
    with rundir.lock_run_dir(out, "--out"):
        for name in rundir.existing_run_files(out):  # --overwrite: the old run's files, only those
            (out / name).unlink(missing_ok=True)
        rundir.remove_stale_temps(out)
        rundir.atomic_write(out / "config.json", json.dumps(record, indent=2))
        return _execute(trainer, out, record, progress, start, stop_when=stop_when)


def resume(out: Path, progress: Any = True) -> dict:
    """Continue the run in `out` (its settings come from `out/config.json`) to the end.

    A finished run is left as it is and its summary returned. The results equal those of an
    uninterrupted run, however often and wherever it was stopped.
    """
    start = time.perf_counter()
    status = rundir.inspect_run(Path(out))
    if status.finished:
        return status.summary
    LogSettings.from_record(status.record).check(status.out)
    with rundir.lock_run_dir(status.out, "--resume"):
        status = rundir.inspect_run(
            status.out
        )  # again, under the lock: it may have ended meanwhile
        if status.finished:
            return status.summary
        trainer = Trainer(status.run, status.algo_config)
        return _execute(trainer, status.out, status.record, progress, start, from_checkpoint=True)


def _execute(trainer: Trainer, *args: Any, **kwargs: Any) -> dict:
    """`_run_chunks`, then the trainer's host envs closed however it ends (async: its worker
    processes end with the run, on an error or Ctrl-C too)."""
    from evoac.envs.host import close_host_envs

    try:
        return _run_chunks(trainer, *args, **kwargs)
    finally:
        close_host_envs(trainer.env)


def _run_chunks(
    trainer: Trainer,
    out: Path | None,
    record: dict,
    progress: Any,
    start: float,
    from_checkpoint: bool = False,
    files: dict[str, bytes | str] | None = None,
    stop_when: StopRule | None = None,
) -> dict:
    """Run the chunks from the checkpoint in `out` (if `from_checkpoint`) or from the start;
    with `files`, put there what a run directory would hold at the end (`train_in_memory`);
    `stop_when` as `train`'s."""
    digest = rundir.config_digest(record)
    history, carries, next_block = History(), None, 0
    stopped = False
    elapsed_before, compile_s, resumes = 0.0, 0.0, 0
    if from_checkpoint:
        checkpoint = rundir.load_checkpoint(out, trainer, digest)
        resumes = 1
        if checkpoint is not None:
            carries, history = trainer.place(checkpoint.carries), checkpoint.history
            next_block = checkpoint.next_block
            elapsed_before, compile_s = checkpoint.elapsed_s, checkpoint.compile_s
            resumes = checkpoint.resumes + 1
        rundir.remove_stale_temps(out)

    def pending() -> bool:
        if stopped or next_block >= trainer.total_blocks:
            return False
        return bool(trainer.training_on_host(carries).any())

    compiled = None
    curves = CurvesFile(trainer.entry.generational)
    first_iteration = int(history.columns["iteration"].max()) + 1 if len(history) else 1
    log = LogSettings.from_record(record)
    with (
        RunLogger(log, out, record, first_iteration) as logger,  # opened first: fails fast
        RunProgress(progress, trainer) as bar,  # from here: compiling shows, and is timed
    ):
        if carries is None:
            try:
                carries, compiled, compile_s = trainer.start()
            except Exception as err:  # a host env's reset, in an algorithm's initial state
                from evoac.envs.host import host_env_failure

                failure = host_env_failure(err)
                if failure is None:
                    raise
                raise failure from None
        elif pending():
            compiled, seconds = trainer.compile(carries)
            compile_s += seconds
        if compiled is not None:
            bar.compiled(carries)
        if len(history):
            bar.update(trainer, carries, history)
        logged_until = elapsed_before + time.perf_counter() - start

        def record_chunk(
            out_chunk: dict, snapshot: SeedCarry | None, block: int, elapsed: float
        ) -> None:
            nonlocal logged_until, stopped
            rows = history.add_chunk(
                trainer.seeds, out_chunk, trainer.spec.threshold, trainer.episode_sources
            )
            # Logged before the checkpoint: a kill between the two makes the resumed run log
            # the chunk again (the logger drops the first copy), never skip it.
            logger.log_chunk(rows, elapsed - logged_until)
            logged_until = elapsed
            if out is not None:
                rundir.save_checkpoint(
                    out, trainer, snapshot, history, block, digest, elapsed, compile_s, resumes
                )
                partial = partial_summary(trainer, snapshot, history, block, elapsed, compile_s)
                rundir.save_progress(out, curves, history, partial | {"resumes": resumes})
            if snapshot is not None:
                bar.update(trainer, snapshot, history)
            if stop_when is not None and not stopped and block < trainer.total_blocks:
                stopped = bool(stop_when(history))

        # Each chunk is recorded (history, checkpoint, progress) while the next one runs, so
        # the host's work does not leave the devices idle. The next call donates the carries:
        # the checkpoint and the progress bar read a host copy.
        finished = None
        try:
            while compiled is not None and pending():
                carries, out_chunk = compiled(carries, jnp.int32(next_block), *trainer.lane_args)
                next_block += trainer.chunk_blocks
                if finished is not None:
                    record_chunk(*finished)
                    finished = None
                snapshot = None
                if out is not None or bar.enabled:
                    snapshot = jax.tree.map(lambda x: np.array(rundir.to_host(x)), carries)
                elapsed = elapsed_before + time.perf_counter() - start
                finished = (out_chunk, snapshot, next_block, elapsed)
        except Exception as err:
            from evoac.envs.host import HostEnvError, host_env_failure

            failure = host_env_failure(err)
            if failure is None:
                raise
            if finished is not None:  # the last chunk that ran to its end: its checkpoint
                record_chunk(*finished)
            hint = f"; continue it with evoac train --resume {out}" if out is not None else ""
            raise HostEnvError(f"{failure}{hint}") from None
        if finished is not None:
            record_chunk(*finished)
    wall = elapsed_before + time.perf_counter() - start
    if stopped:
        partial = partial_summary(trainer, carries, history, next_block, wall, compile_s)
        return partial | {"resumes": resumes, "stopped": True}
    if files is not None:  # the last checkpoint, as a run directory keeps it (before the solves)
        host = jax.tree.map(lambda x: np.array(rundir.to_host(x)), carries)
        files[rundir.CHECKPOINT_FILE] = rundir.checkpoint_bytes(
            trainer, host, history, next_block, digest, wall, compile_s, resumes
        )
    summary = build_summary(trainer, carries, history, wall, compile_s)
    summary["resumes"] = resumes
    if out is not None:
        rundir.save_results(out, trainer, carries, history, summary, curves)
    if files is not None:
        files.update(rundir.result_files(trainer, carries, history, summary))
    return summary


def partial_summary(
    trainer: Trainer,
    carries: SeedCarry,
    history: History,
    next_block: int,
    elapsed: float,
    compile_s: float,
) -> dict:
    """summary.partial.json: summary.json of the run so far, with `"partial": true`, the
    evaluation blocks done, and the seeds still training marked `"status": "training"`."""
    summary = build_summary(trainer, carries, history, elapsed, compile_s)
    training = trainer.training_on_host(carries)
    for entry, still in zip(summary["per_seed"], training.tolist(), strict=True):
        if still:
            entry["status"] = "training"
    return {
        "partial": True,
        "blocks_done": int(next_block),
        "total_blocks": int(trainer.total_blocks),
        "seeds_training": int(training.sum()),
        **summary,
    }
