"""Running a sweep's trials: `run_group` runs trials one after the other in this process; the
executors hand groups of trials to it in worker processes.

- local: `workers` 1 runs the groups here; more spawn that many processes (concurrent.futures),
  each with as many CPU devices and OpenMP threads as its share of this process's cores, set
  before its JAX starts, so that the processes do not fight over cores (XLA runs a device's
  program on about one core).
- ray: one Ray task per group, `max_retries` times retried when its worker dies; the retry
  resumes each trial from its run directory's checkpoint (`evoac.runner.train(resume=True)`).

This module imports no JAX: a spawned worker sets its devices up before JAX starts.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from evoac.jax_setup import configure_jax

if TYPE_CHECKING:
    from evoac.experiments.sweep.spec import Trial

TRIALS_DIR = "trials"
MAX_RETRIES = 3
"""How often Ray runs a group again after its worker died."""


def trial_dir(sweep_dir: Path, trial: Trial) -> Path:
    return Path(sweep_dir) / TRIALS_DIR / trial.name


def run_group(trials: Sequence[Trial], sweep_dir: Path) -> list[str]:
    """Train `trials` into their run directories under `sweep_dir` (each continued from its
    checkpoint, or left as it is if finished); return their names.

    The unit of work an executor hands a worker: one trial, or trials of one
    `Trial.batch_key` (differing only in batchable fields), trained as one batched program
    (`evoac.runner.batched`)."""
    from evoac.runner import train, train_batched

    if len(trials) > 1:
        run, _ = trials[0].configure()
        configs = [trial.configure()[1] for trial in trials]
        outs = [trial_dir(sweep_dir, trial) for trial in trials]
        train_batched(run, configs, outs, progress=False, resume=True)
        return [trial.name for trial in trials]
    for trial in trials:
        run, config = trial.configure()
        train(run, config, trial_dir(sweep_dir, trial), progress=False, resume=True)
    return [trial.name for trial in trials]


def plan_groups(trials: Sequence[Trial], batch: bool = False) -> list[list[Trial]]:
    """The groups the executors hand out: one trial each, so that every worker has work; with
    `batch`, the trials of each `Trial.batch_key` together (one program each), checked to
    differ only in batchable fields (one-line `EvoacError` naming the first that is not)."""
    if not batch:
        return [[trial] for trial in trials]
    from evoac.config import FieldError
    from evoac.errors import EvoacError
    from evoac.runner.batched import varying_fields

    groups: dict[tuple, list[Trial]] = {}
    for trial in trials:
        groups.setdefault(trial.batch_key, []).append(trial)
    for group in groups.values():
        if len(group) > 1:
            try:
                varying_fields(group[0].algo, [trial.configure()[1] for trial in group])
            except FieldError as err:
                named = err.named(lambda _cls, field: f"--grid {field}")
                raise EvoacError(f"--batch: {named} (or drop --batch)") from None
    return list(groups.values())


def worker_devices(workers: int) -> int:
    """Each local worker's CPU devices: its share of this process's cores (at least one)."""
    return max(1, len(os.sched_getaffinity(0)) // workers)


def _start_worker(devices: int, sweep_pid: int) -> None:
    """A local worker's start, before its JAX: as many CPU devices and OpenMP threads as its
    share of the cores. Not pinned to cores: on a shared machine, pinned workers measured
    slower (benchmarks/sweep_workers.py)."""
    os.environ["OMP_NUM_THREADS"] = str(devices)
    configure_jax(cpu_devices=devices)
    threading.Thread(target=_exit_with_sweep, args=(sweep_pid,), daemon=True).start()


def _exit_with_sweep(sweep_pid: int) -> None:
    """End this worker once the sweep that spawned it is gone (a `kill` of the sweep reaches
    only its own process; it may be gone before this worker started): its trial resumes from
    its checkpoint with `--resume`."""
    while os.getppid() == sweep_pid:
        time.sleep(1.0)
    os._exit(1)


def run_local(
    groups: Sequence[list[Trial]],
    sweep_dir: Path,
    workers: int,
    on_done: Callable[[list[Trial]], None],
) -> None:
    """Run `groups` here (`workers` 1) or in `workers` spawned processes; `on_done(group)`
    after each, in the order they end."""
    if workers <= 1:
        for group in groups:
            run_group(group, sweep_dir)
            on_done(group)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from evoac.errors import EvoacError

    context = multiprocessing.get_context("spawn")  # JAX's threads do not survive a fork
    with ProcessPoolExecutor(
        workers,
        mp_context=context,
        initializer=_start_worker,
        initargs=(worker_devices(workers), os.getpid()),
    ) as pool:
        futures = {pool.submit(run_group, group, sweep_dir): group for group in groups}
        try:
            for future in as_completed(futures):
                future.result()
                on_done(futures[future])
        except BrokenProcessPool:
            raise EvoacError(
                f"a worker process died; continue the sweep with evoac sweep --resume {sweep_dir}"
            ) from None
        finally:
            for future in futures:
                future.cancel()


def connect_ray(address: str | None):  # noqa: ANN201 - the ray module
    """Ray, connected to the cluster at `address` ("auto": the running one; None: the
    running one, else a new local one); one-line `EvoacError`s where there is none."""
    from evoac.errors import EvoacError

    if address not in (None, "auto"):
        _check_reachable(address)
    try:
        import ray
    except ImportError:
        raise EvoacError(
            "--executor ray needs Ray: pip install 'evoac[cluster]' (in a clone: "
            "pip install -e '.[cluster]')"
        ) from None
    if ray.is_initialized():
        return ray
    try:
        with warnings.catch_warnings():  # JAX's warning on fork: Ray's subprocesses exec at once
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            ray.init(address=address, logging_level="warning")
    except (ConnectionError, RuntimeError, ValueError) as err:
        detail = " ".join(str(err).split()).split(". ")[0]
        raise EvoacError(f"--ray-address {address}: no Ray cluster found ({detail})") from None
    return ray


def _check_reachable(address: str) -> None:
    """A HOST:PORT that takes no TCP connection within seconds: one line, before Ray's own
    attempts (which retry for a minute)."""
    from evoac.errors import EvoacError

    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise EvoacError(f"--ray-address {address!r} is not allowed; expected auto or HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as err:
        raise EvoacError(
            f"--ray-address {address} is unreachable ({err.strerror or err}); start the "
            "cluster (ray start --head) or leave --ray-address out for a local one"
        ) from None


def _ray_group(records: list[dict], sweep_dir: str, cpus: int) -> list[str]:
    """A Ray task: its CPU devices set, then the group. The trials come as records, whose
    unpickling imports nothing: JAX starts only after `configure_jax`, in a fresh worker."""
    configure_jax(cpu_devices=cpus)
    from evoac.experiments.sweep.spec import Trial

    return run_group([Trial.from_record(r) for r in records], Path(sweep_dir))


def run_ray(
    groups: Sequence[list[Trial]],
    sweep_dir: Path,
    ray,  # noqa: ANN001 - the module `connect_ray` returned
    cpus_per_group: int,
    on_done: Callable[[list[Trial]], None],
) -> None:
    """One Ray task per group (`cpus_per_group` CPUs and as many JAX devices each),
    retried `MAX_RETRIES` times if its worker dies; `on_done(group)` after each."""
    from evoac.errors import EvoacError

    task = ray.remote(num_cpus=cpus_per_group, max_retries=MAX_RETRIES)(_ray_group)
    where = str(Path(sweep_dir).resolve())  # the workers' own directory may be another
    pending = {
        task.remote([t.to_record() for t in group], where, cpus_per_group): group
        for group in groups
    }
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            try:
                ray.get(ref)
            except ray.exceptions.RayTaskError as err:
                cause = err.cause if isinstance(err.cause, Exception) else None
                if isinstance(cause, EvoacError):
                    raise EvoacError(str(cause)) from None
                raise
            except ray.exceptions.RayError as err:
                raise EvoacError(
                    f"a Ray task failed {MAX_RETRIES + 1} times ({type(err).__name__}); "
                    f"continue the sweep with evoac sweep --resume {sweep_dir}"
                ) from None
            on_done(pending.pop(ref))
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
