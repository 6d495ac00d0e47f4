"""Experiment logging to TensorBoard and Weights & Biases (`--log`), from the rows the runner
records: the runner hands each chunk's rows over on the host, before its checkpoint. Only the
runner does this I/O; algorithms stay pure.

Every scalar's step is the iteration (numbered as in curves.csv, from 1), which all seeds
share; a seed's training env steps and episodes are the scalars `charts/train_steps` and
`charts/train_episodes`. A tag is the mean over the seeds that ran that iteration (a seed that
stopped early drops out), `TAG_q25` and `TAG_q75` their quartiles; with `per_seed`, each
seed's own values go under `seed_K/TAG` too. Tags, like CleanRL's:

    charts/return_mean, charts/return_max   the iteration's training episodes (+ quartiles)
    charts/train_episodes, charts/train_steps   cumulative per seed, mean over seeds
    charts/seeds_training                   seeds that ran the iteration
    eval/return_mean, eval/confirm_return_mean   where the iteration ended an evaluation block
    losses/..., es/..., a2c/..., ea2c/..., explore/...   the algorithm's own (+ quartiles)
    perf/steps_per_s                        all seeds' training steps per second of the chunk
                                            (compile excluded), at its last iteration
"""

from __future__ import annotations

import hashlib
import os
import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evoac.errors import EvoacError
from evoac.runner.rundir import config_digest

LOG_BACKENDS = ("tensorboard", "wandb")
"""What `--log` accepts; each writes into the run directory under its own name."""
INSTALL_HINT = "pip install -e '.[log]'"
_QUARTILE_TAGS = {
    "return_mean": "charts/return_mean",
    "return_max": "charts/return_max",
    "eval_return_mean": "eval/return_mean",
    "confirm_return_mean": "eval/confirm_return_mean",
}
_MEAN_TAGS = {"train_episodes": "charts/train_episodes", "train_steps": "charts/train_steps"}
_PACKAGES = {"tensorboard": "tensorboardX", "wandb": "wandb"}


@dataclass(frozen=True)
class LogSettings:
    """Where a run logs its per-iteration metrics: `backends` from `LOG_BACKENDS`, and with
    `per_seed` each seed's values besides the aggregates over seeds."""

    backends: tuple[str, ...] = ()
    per_seed: bool = False

    def __post_init__(self) -> None:
        unknown = [b for b in self.backends if b not in LOG_BACKENDS]
        if unknown or not isinstance(self.backends, tuple):
            raise EvoacError(
                f"--log {','.join(map(str, self.backends))!r} is not allowed; expected "
                f"{', '.join(LOG_BACKENDS)} or both, comma-separated"
            )

    @classmethod
    def parse(cls, text: str | None, per_seed: bool = False) -> LogSettings:
        """From `--log tensorboard,wandb` and `--log-per-seed`."""
        backends = tuple(dict.fromkeys(b.strip() for b in (text or "").split(",") if b.strip()))
        if per_seed and not backends:
            raise EvoacError("--log-per-seed needs --log tensorboard or --log wandb")
        return cls(backends, per_seed)

    @classmethod
    def from_record(cls, record: dict) -> LogSettings:
        """The settings a run's config.json names (none before logging existed)."""
        logging = record.get("logging") or {}
        return cls(tuple(logging.get("backends", ())), bool(logging.get("per_seed", False)))

    def to_record(self) -> dict:
        return {"backends": list(self.backends), "per_seed": self.per_seed}

    def check(self, out: Path | None) -> None:
        """One-line errors, before anything runs: no run directory to log into, a backend's
        package missing."""
        import importlib.util

        if self.backends and out is None:
            raise EvoacError("--log writes into the run directory: give --out")
        for backend in self.backends:
            if importlib.util.find_spec(_PACKAGES[backend]) is None:
                raise EvoacError(
                    f"--log {backend} needs {_PACKAGES[backend]}, in the log extra: {INSTALL_HINT}"
                )


def iteration_scalars(rows: dict[str, np.ndarray], per_seed: bool = False) -> dict[int, dict]:
    """`{iteration: {tag: value}}` of a chunk's rows (`History.add_chunk`), iterations ascending."""
    iterations, row_iteration = np.unique(rows["iteration"], return_inverse=True)
    seeds, row_seed = np.unique(rows["seed"], return_inverse=True)
    scalars: dict[int, dict] = {int(i): {} for i in iterations}
    steps = iterations.tolist()

    def table(column: str) -> np.ndarray:  # [iteration, seed], NaN where a seed has no value
        values = np.full((len(iterations), len(seeds)), np.nan)
        values[row_iteration, row_seed] = rows[column]
        return values

    def put(tag: str, values: np.ndarray, quartiles: bool) -> None:
        present = ~np.isnan(values).all(axis=1)
        if not present.any():
            return
        found = values[present]
        columns = {tag: np.nanmean(found, axis=1)}
        if quartiles:
            q25, q75 = _row_quantiles(found, (0.25, 0.75))
            columns |= {f"{tag}_q25": q25, f"{tag}_q75": q75}
        at = [steps[i] for i in np.flatnonzero(present)]
        for name, column in columns.items():
            for step, value in zip(at, column.tolist(), strict=True):
                scalars[step][name] = value
        if per_seed:
            names = np.array([f"seed_{seed}/{tag}" for seed in seeds.tolist()], dtype=object)
            for i in np.flatnonzero(present).tolist():
                has = ~np.isnan(values[i])
                pairs = zip(names[has].tolist(), values[i, has].tolist(), strict=True)
                scalars[steps[i]].update(pairs)

    reported = sorted(name for name in rows if "/" in name)
    for column, tag in (*_QUARTILE_TAGS.items(), *((name, name) for name in reported)):
        put(tag, table(column), quartiles=True)
    for column, tag in _MEAN_TAGS.items():
        put(tag, table(column), quartiles=False)
    for step, count in zip(steps, np.bincount(row_iteration).tolist(), strict=True):
        scalars[step]["charts/seeds_training"] = count
    return scalars


def _row_quantiles(values: np.ndarray, qs: tuple[float, ...]) -> list[np.ndarray]:
    """`np.nanquantile(values, q, axis=1)` (linear interpolation) for rows with a value each,
    without its Python loop over rows."""
    ordered = np.sort(values, axis=1)  # NaN last
    count = (~np.isnan(values)).sum(axis=1)
    found = []
    for q in qs:
        position = q * (count - 1)
        below = np.floor(position).astype(np.int64)
        above = np.minimum(below + 1, count - 1)
        low = np.take_along_axis(ordered, below[:, None], axis=1)[:, 0]
        high = np.take_along_axis(ordered, above[:, None], axis=1)[:, 0]
        found.append(low + (high - low) * (position - below))
    return found


class RunLogger:
    """The run's open backends (none: every call does nothing); a context manager that closes
    them.

    `first_iteration` is the first iteration this process logs: TensorBoard drops what an
    earlier process logged from there on (the part of a killed run after its checkpoint, or
    an overwritten run), so a resumed run's curves have each iteration once.
    """

    def __init__(
        self, settings: LogSettings | None, out: Path | None, record: dict, first_iteration: int
    ):
        self.writers: list[Any] = []
        if settings is None or not settings.backends:
            return
        settings.check(out)
        self.per_seed = settings.per_seed
        try:
            for backend in settings.backends:
                if backend == "tensorboard":
                    self.writers.append(_TensorBoard(out / "tensorboard", first_iteration))
                else:
                    self.writers.append(_Wandb(out, record))
        except BaseException:
            self.__exit__()
            raise

    def log_chunk(self, rows: dict[str, np.ndarray], seconds: float) -> None:
        """Write a chunk's rows; `seconds` is the chunk's wall time, for `perf/steps_per_s`."""
        if not self.writers or not len(rows["iteration"]):
            return
        scalars = iteration_scalars(rows, self.per_seed)
        steps = float(rows["iteration_steps"].sum())
        scalars[max(scalars)]["perf/steps_per_s"] = steps / max(seconds, 1e-9)
        for writer in self.writers:
            writer.write(scalars)

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: Any) -> bool:
        for writer in self.writers:
            writer.close()
        return False


class _TensorBoard:
    """An event file in `logdir`, written synchronously in TensorBoard's record format (the
    protos and checksum of tensorboardX): one event per iteration holding all its tags, handed
    to the OS when `write` returns, so that a running or killed run's file holds every chunk
    logged. (tensorboardX's writers queue events to a thread and fsync at every flush.)"""

    def __init__(self, logdir: Path, first_iteration: int):
        from tensorboardX.proto.event_pb2 import Event, SessionLog
        from tensorboardX.proto.summary_pb2 import Summary
        from tensorboardX.record_writer import masked_crc32c

        self.Event, self.Summary, self.crc = Event, Summary, masked_crc32c
        logdir.mkdir(parents=True, exist_ok=True)
        # Readers order a directory's files by name: the second, then the nanoseconds.
        now = time.time_ns()
        name = f"events.out.tfevents.{now // 10**9}.{socket.gethostname()}.{now}"
        self.file = open(logdir / name, "ab")  # noqa: SIM115 (closed by `close`)
        self._write(Event(wall_time=now / 1e9, file_version="brain.Event:2"))
        # TensorBoard's readers drop earlier events from this step on (SummaryWriter's
        # purge_step).
        start = SessionLog(status=SessionLog.START)
        self._write(Event(step=first_iteration, wall_time=now / 1e9, session_log=start))
        self.file.flush()

    def _write(self, event: Any) -> None:
        data = event.SerializeToString()
        header = struct.pack("<Q", len(data))
        crc = struct.pack("<I", self.crc(header)), struct.pack("<I", self.crc(data))
        self.file.write(header + crc[0] + data + crc[1])

    def write(self, scalars: dict[int, dict]) -> None:
        Value, now = self.Summary.Value, time.time()
        for step, tags in scalars.items():
            values = [Value(tag=tag, simple_value=value) for tag, value in tags.items()]
            self._write(self.Event(step=step, wall_time=now, summary=self.Summary(value=values)))
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class _Wandb:
    """A W&B run in `out/wandb` (offline with `WANDB_MODE=offline`), named after `out`, with
    the run's config.json as its config. Its id comes from the directory and the settings, so
    `--resume` continues the same W&B run; W&B keeps the first value of a step it already has.
    """

    def __init__(self, out: Path, record: dict):
        import wandb

        where = str(out.resolve())
        run_id = hashlib.sha256(f"{where}\n{config_digest(record)}".encode()).hexdigest()[:16]
        try:
            self.run = wandb.init(
                project=os.environ.get("WANDB_PROJECT", "evoac"),
                dir=str(out),
                name=out.name,
                id=run_id,
                resume="allow",
                config={k: v for k, v in record.items() if k != "logging"},
            )
        except Exception as err:  # wandb raises its own types: no login, no network, ...
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise EvoacError(
                f"--log wandb could not start a W&B run ({reason}); log in with `wandb login`, "
                f"or log offline with WANDB_MODE=offline, then evoac train --resume {out}"
            ) from None

    def write(self, scalars: dict[int, dict]) -> None:
        for step, tags in scalars.items():
            self.run.log(tags, step=step)

    def close(self) -> None:
        self.run.finish()
