"""The Gymnasium envs behind a host env pool (`evoac.envs.host`): stepped in this process
(`sync`, as `gymnasium.vector.SyncVectorEnv` does) or in worker processes (`async`, as
`gymnasium.vector.AsyncVectorEnv` does).

The pool sends a batch of calls, one per lane: `("reset", lane, seed)` or `("step", lane,
action, reset_seed)` (`reset_seed` None: no auto-reset), and gets one result per call: the
first observation of a reset; `(obs, reward, terminated, truncated, first_obs)` of a step,
`first_obs` the next episode's first observation where the episode ended and `reset_seed`
was given, else None. An exception raised by an env is an `EnvCallError` naming the call.

`async` steps the envs in worker processes, as `AsyncVectorEnv` does, but at most one per
CPU core (or `workers`): lane k lives in worker k mod workers, so an ES population does not
start a process per candidate lane, and processes that outnumber the cores only add
switches (CartPole on 2 cores: 16 workers took 47 ms a step of 16 lanes, 2 workers 1 ms).
Workers are spawned (never forked from the multithreaded JAX process) as lanes are made, so
a script that trains async needs Python's `if __name__ == "__main__":` guard. Each batch
goes to every worker at once, then the pool waits for them all, so the workers step their
lanes side by side. A worker ignores Ctrl-C (the pool's process decides), exits when the
pool closes it or its pipe to the pool breaks (the pool's process died), and closes its
envs on the way out; the processes are daemons, so none outlives the interpreter that
started them.

This module imports only numpy and Gymnasium: a worker starts without JAX.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import signal
import threading
import warnings
from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium
import numpy as np

VECTOR_MODES = ("sync", "async")
"""How `gymnasium/ID` envs are stepped: in the training process, or in worker processes."""

Call = tuple
"""`("reset", lane, seed)` or `("step", lane, action, reset_seed | None)`."""


class EnvCallError(Exception):
    """A call of a batch that failed: its `position`, the env method that raised (`call`:
    make, reset or step) and `what` happened (`the env raised TypeName: message`)."""

    def __init__(self, position: int, call: str, what: str):
        super().__init__(f"{what} in {call}()")
        self.position, self.call, self.what = position, call, what


def make_gymnasium(env: str | gymnasium.envs.registration.EnvSpec) -> Any:
    """`gymnasium.make` of an id or a registered spec, without the env checker (its
    warnings, e.g. CartPole-v0 "is out of date", say nothing evoac acts on)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gymnasium.make(env, disable_env_checker=True)


STEP_UNWRAPPED = True
"""Step an env that `gymnasium.make` wrapped in its time limit and order check alone through
`DirectTimeLimit` (the plain path, with this False: through the wrappers)."""


class DirectTimeLimit:
    """`gymnasium.make`'s `TimeLimit(OrderEnforcing(env))` with the env stepped directly and
    the limit counted here: the same results for about 3 us less a step (two wrapper calls)."""

    def __init__(self, wrapped: Any):
        self.wrapped, self.env = wrapped, wrapped.unwrapped
        self.limit, self.steps = wrapped._max_episode_steps, 0

    def reset(self, seed: int | None = None) -> tuple:
        self.steps = 0
        return self.env.reset(seed=seed)

    def step(self, action: Any) -> tuple:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, reward, terminated, truncated or self.steps >= self.limit, info

    def close(self) -> None:
        self.wrapped.close()


def steppable(env: Any) -> Any:
    """`env`, or `DirectTimeLimit` of it where its wrappers are exactly the time limit and the
    order check (and `STEP_UNWRAPPED`)."""
    common = gymnasium.wrappers.common
    if (
        STEP_UNWRAPPED
        and type(env) is common.TimeLimit
        and type(env.env) is common.OrderEnforcing
        and env.env.env is env.unwrapped
    ):
        return DirectTimeLimit(env)
    return env


def _flat(obs: Any) -> np.ndarray:
    return np.asarray(obs, np.float32).reshape(-1)


def run_calls(envs: Sequence[Any] | dict[int, Any], calls: Sequence[Call]) -> list:
    """Every call of a batch, in order, on `envs[lane]` (an exception in place of an env:
    its `make` raised); the first env exception ends the batch as an `EnvCallError`."""
    results = []
    for position, call in enumerate(calls):
        env, method = envs[call[1]], "make"
        try:
            if isinstance(env, Exception):
                raise env
            if call[0] == "reset":
                method = "reset"
                results.append(_flat(env.reset(seed=call[2])[0]))
                continue
            method = "step"
            obs, reward, terminated, truncated, _ = env.step(call[2])
            first = None
            if (terminated or truncated) and call[3] is not None:
                method = "reset"
                first = _flat(env.reset(seed=call[3])[0])
            results.append((_flat(obs), float(reward), bool(terminated), bool(truncated), first))
        except Exception as err:
            raise EnvCallError(
                position, method, f"the env raised {type(err).__name__}: {err}"
            ) from err
    return results


class LocalEnvs:
    """`sync`: the lanes' envs in this process, stepped one after the other."""

    def __init__(self, spec: gymnasium.envs.registration.EnvSpec):
        self._spec, self._envs = spec, []

    def add(self) -> None:
        """A new lane (its env), numbered from 0 in the order they are added; an exception
        of the env's `make` comes with the lane's first call, as in a worker."""
        try:
            self._envs.append(steppable(make_gymnasium(self._spec)))
        except Exception as err:
            self._envs.append(err)

    def run(self, calls: Sequence[Call]) -> list:
        return run_calls(self._envs, calls)

    def close(self) -> None:
        for env in self._envs:
            if not isinstance(env, Exception):
                env.close()
        self._envs.clear()

    @property
    def worker_pids(self) -> list[int]:
        return []


def available_cpus() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class WorkerEnvs:
    """`async`: the lanes' envs in up to `workers` (default: one per CPU core) worker
    processes, each stepping its lanes while the others step theirs."""

    def __init__(self, spec: gymnasium.envs.registration.EnvSpec, workers: int = 0):
        self._spec = spec
        self._max_workers = workers or available_cpus()
        self._context = multiprocessing.get_context("spawn")
        self._processes: list[Any] = []
        self._pipes: list[Any] = []
        self._lanes = 0

    @staticmethod
    def check_sendable(spec: gymnasium.envs.registration.EnvSpec) -> None:
        """Raise `pickle.PicklingError`/`TypeError`/`AttributeError` where a worker could
        not be sent the env's spec (an entry point defined in a function, a lambda)."""
        pickle.dumps(spec)

    def add(self) -> None:
        """A new lane: its env is made in its worker (errors come with its first call)."""
        lane, worker = self._lanes, self._lanes % self._max_workers
        if worker == len(self._processes):
            ours, theirs = self._context.Pipe()
            process = self._context.Process(
                target=_serve, args=(theirs, self._spec), daemon=True, name="evoac-env-worker"
            )
            process.start()
            theirs.close()
            self._processes.append(process)
            self._pipes.append(ours)
        self._pipes[worker].send(("add", lane))
        self._lanes += 1

    def run(self, calls: Sequence[Call]) -> list:
        workers = len(self._processes)
        positions: list[list[int]] = [[] for _ in range(workers)]
        for position, call in enumerate(calls):
            positions[call[1] % self._max_workers].append(position)
        busy = [w for w in range(workers) if positions[w]]
        for worker in busy:
            batch = [calls[p] for p in positions[worker]]
            self._send(worker, positions[worker][0], batch[0][0], ("run", batch))
        results: list[Any] = [None] * len(calls)
        failures = []
        for worker in busy:  # every reply is read, so no worker is left a batch behind
            try:
                reply = self._pipes[worker].recv()
            except (EOFError, OSError):
                first = positions[worker][0]
                failures.append(self._died(worker, first, calls[first][0]))
                continue
            if reply[0] == "error":
                _, local, method, what = reply
                failures.append(EnvCallError(positions[worker][local], method, what))
                continue
            for position, result in zip(positions[worker], reply[1], strict=True):
                results[position] = result
        if failures:
            raise min(failures, key=lambda failure: failure.position)
        return results

    def _send(self, worker: int, position: int, method: str, message: Any) -> None:
        try:
            self._pipes[worker].send(message)
        except (BrokenPipeError, OSError):
            raise self._died(worker, position, method) from None

    def _died(self, worker: int, position: int, method: str) -> EnvCallError:
        process = self._processes[worker]
        process.join(timeout=1)
        what = f"its worker process {process.pid} died (exit code {process.exitcode})"
        return EnvCallError(position, method, what)

    def close(self) -> None:
        """End every worker (asked first, then terminated) and forget the lanes; a Ctrl-C
        meanwhile is raised once they are gone (it would otherwise leave them running)."""
        with _ctrl_c_after():
            self._end_workers()

    def _end_workers(self) -> None:
        for pipe in self._pipes:
            with contextlib.suppress(BrokenPipeError, OSError):
                pipe.send(None)
        for process in self._processes:
            process.join(timeout=2)
            if process.is_alive():
                process.terminate()
                process.join(timeout=2)
            if process.is_alive():
                process.kill()
                process.join()
        for pipe in self._pipes:
            pipe.close()
        self._processes.clear()
        self._pipes.clear()
        self._lanes = 0

    @property
    def worker_pids(self) -> list[int]:
        """The process ids of the running workers."""
        return [process.pid for process in self._processes]


@contextlib.contextmanager
def _ctrl_c_after() -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) back until the block is done, then raise it; in threads other
    than the main one, where Python takes no signals, nothing to hold."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pressed = []
    previous = signal.signal(signal.SIGINT, lambda *_: pressed.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if pressed and callable(previous):
        previous(signal.SIGINT, None)  # Python's own handler raises KeyboardInterrupt


def _serve(pipe: Any, spec: gymnasium.envs.registration.EnvSpec) -> None:
    """A worker: makes its lanes' envs and runs the batches it is sent, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the pool's process
    envs: dict[int, Any] = {}
    try:
        while True:
            try:
                message = pipe.recv()
            except (EOFError, OSError):  # the pool's process is gone
                return
            if message is None:
                return
            kind, payload = message
            if kind == "add":
                try:
                    envs[payload] = steppable(make_gymnasium(spec))
                except Exception as err:
                    envs[payload] = err
                continue
            try:
                reply = ("ok", run_calls(envs, payload))
            except EnvCallError as err:
                reply = ("error", err.position, err.call, err.what)
            try:
                pipe.send(reply)
            except (BrokenPipeError, OSError):
                return
    finally:
        for env in envs.values():
            if not isinstance(env, Exception):
                with contextlib.suppress(Exception):  # the user's env: nothing left to report to
                    env.close()
