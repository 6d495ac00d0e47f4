"""Gymnasium environments stepped on the host: `--env gymnasium/ID`.

`HostEnv` is a gymnax-interface env whose `reset_env`, `step_env` and `step` call the host
through `jax.pure_callback`, so every algorithm runs on it unchanged, with its policy and its
update compiled as for a JAX env. Under `vmap` (seeds, members, episodes) a callback takes the
whole batch (`vmap_method="broadcast_all"`): one host call resets or steps every lane of the
batch in a loop, as `gymnasium.vector.SyncVectorEnv` does.

The JAX state of an env is a handle into a `HostEnvPool`, `(lane, episode serial)`, and the
truncation flag of its last step. A reset takes a free lane (a Gymnasium env with no episode
in progress; a new one when none is free) and seeds the episode from the JAX key, so an
episode is the same whichever lane runs it and resumed runs of episodic algorithms equal
uninterrupted ones. Lanes are handed out as resets arrive, so the handles of seeds, members,
episodes and devices never collide; the pool holds as many envs as the most episodes in
progress at once (a batch's width: seeds x parallel episodes, ES's queued candidates all at
once). The handle goes into, and comes out of, each step, so no step can be reordered or
merged with another.

A rollout steps its finished lanes on, masked, until its longest episode ends; the host skips
those steps (a lane whose serial has moved on, or whose episode ended) and returns zeros: they
cost a pass through the batch, never an env step. The env's own randomness is its own, seeded
at each reset; the key of `step_env` is not used.

An exception raised by the env's `reset` or `step` is kept (`HostEnvError`, naming the env,
the call and the step) and aborts the compiled program; the runner turns it into that one line
(`host_env_failure`) and leaves the run's last checkpoint in place. Host env states cannot be
checkpointed: at a checkpoint an episodic algorithm has no episode in progress, but PPO's
running episodes are lost when a run resumes in a new process: each such env reports its
episode truncated at its first step after the resume (reward 0, the observation it had, a
fresh episode next), so that episode counts with the return it had reached.
"""

from __future__ import annotations

import logging
import math
import pickle
import threading
from collections.abc import Callable
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from evoac.envs import specs
from evoac.envs.gym_vector import (
    VECTOR_MODES,
    Call,
    EnvCallError,
    LocalEnvs,
    WorkerEnvs,
    make_gymnasium,
)
from evoac.envs.specs import EnvSpec
from evoac.errors import EvoacError

try:  # JAX >= 0.7: a callback on the device's own buffers, with no copies into JAX arrays
    from jax.experimental.buffer_callback import buffer_callback
except ImportError:  # pragma: no cover - older JAX
    buffer_callback = None

PREFIX = "gymnasium/"
"""`--env gymnasium/ID` steps Gymnasium's `ID` on the host."""


class HostEnvError(EvoacError):
    """An exception raised inside a host env's `reset` or `step`, in one line."""


class HostEnvState(struct.PyTreeNode):
    handle: jax.Array  # int32[2]: (lane, episode serial) in the pool
    truncated: jax.Array  # bool: the last step hit the time limit (and did not terminate)
    obs: jax.Array  # the last observation: where a lost episode ends (see `HostEnv.step`)


def gymnasium_spec(env_id: str, vector_mode: str = "sync") -> EnvSpec:
    """The `EnvSpec` of `gymnasium/ID`: horizon from Gymnasium's time limit, thresholds from
    evoac's env of the same id where there is one, else Gymnasium's `reward_threshold` (none:
    never hit, never solved); its envs stepped as `vector_mode` says (`HostEnv.make`)."""
    gym_id = env_id[len(PREFIX) :]
    try:
        env = make_gymnasium(gym_id)
    except gymnasium.error.Error as err:
        raise EvoacError(
            f"--env {env_id}: Gymnasium has no environment {gym_id!r} ({err})"
        ) from None
    try:
        limit = env.spec.max_episode_steps if env.spec is not None else None
        threshold = env.spec.reward_threshold if env.spec is not None else None
        obs_space, action_space = env.observation_space, env.action_space
    finally:
        env.close()
    if not limit:
        raise EvoacError(
            f"--env {env_id}: the env has no time limit; register it with max_episode_steps"
        )
    if not isinstance(obs_space, gymnasium.spaces.Box):
        raise EvoacError(f"--env {env_id}: observation space {obs_space} is not a Box")
    if isinstance(action_space, gymnasium.spaces.Discrete):
        actions = {"num_actions": int(action_space.n)}
    elif isinstance(action_space, gymnasium.spaces.Box):
        actions = {"action_space": "continuous", "action_dims": int(math.prod(action_space.shape))}
    else:
        raise EvoacError(
            f"--env {env_id}: action space {action_space} is neither Discrete nor a Box"
        )
    twin = next((k for k in specs.ENV_SPECS.values() if k.gymnasium_id == gym_id), None)
    if twin is not None and twin.horizon == limit:
        hit, solve = twin.threshold, twin.solve_score
    else:
        hit = solve = math.inf if threshold is None else float(threshold)
    return EnvSpec(
        env_id,
        None,
        limit,
        hit,
        solve,
        f"Gymnasium's {gym_id}, stepped on the host",
        confirm_episodes=twin.confirm_episodes if twin is not None else 0,
        gymnasium_id=gym_id,
        factory=lambda: HostEnv.make(env_id, vector_mode),
        **actions,
    )


class _QuietHostEnvErrors(logging.Filter):
    """JAX logs the traceback of every exception raised in a callback; a host env's error
    is reported in one line by the runner instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        return not isinstance(error, HostEnvError)


_CALLBACK_LOGGER = logging.getLogger("jax._src.callback")
_FAILURES: list[HostEnvError] = []  # the errors raised on the host, newest last
_FAILURES_LOCK = threading.Lock()
_CALLBACK_ERRORS = ("CpuCallback error", "Error when calling buffer callback")
"""How XLA words an exception raised in a `pure_callback` and in a `buffer_callback`."""


def host_env_failure(err: BaseException) -> HostEnvError | None:
    """The host env error that aborted a compiled program with `err`, if one did (and it is
    then forgotten)."""
    with _FAILURES_LOCK:
        if not _FAILURES or not any(text in str(err) for text in _CALLBACK_ERRORS):
            return None
        failure = _FAILURES[-1]
        _FAILURES.clear()
    # JAX keeps the failed program's runtime token and waits on it again at exit, which would
    # print the error a second time, as a traceback, after the one line.
    tokens = getattr(getattr(jax._src, "dispatch", None), "runtime_tokens", None)
    if tokens is not None:
        tokens.clear()
    return failure


def _seeds(keys: np.ndarray) -> list[int]:
    """A Gymnasium seed per raw JAX key (`uint32[n, 2]`)."""
    keys = np.asarray(keys).reshape(-1, 2).astype(np.uint64)
    return ((keys[:, 0] << np.uint64(32)) | keys[:, 1]).tolist()


class HostEnvPool:
    """The Gymnasium envs of one `HostEnv`, one per lane, and the episode each one runs.

    The envs themselves are `gym_vector.LocalEnvs` (`sync`) or `gym_vector.WorkerEnvs`
    (`async`); this class hands out the lanes and keeps their episodes' serials and steps.
    """

    def __init__(self, env_id: str, envs: LocalEnvs | WorkerEnvs, obs_dim: int, action_space: Any):
        self.env_id, self._envs = env_id, envs
        self.obs_dim, self._action_space = obs_dim, action_space
        self._serials: list[int] = []
        self._running: list[bool] = []  # an episode is in progress
        self._episode_steps: list[int] = []
        self._free: list[int] = []  # lanes with no episode in progress
        self.host_steps = 0
        self._closed = False
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._serials)

    @property
    def worker_pids(self) -> list[int]:
        """The process ids of the async workers running now (none for sync)."""
        return self._envs.worker_pids

    def _fail(self, calls: list[Call], err: EnvCallError) -> HostEnvError:
        lane = calls[err.position][1]
        self._running[lane] = False  # the env may be broken: its lane is never reused
        self.host_steps += sum(call[0] == "step" for call in calls[: err.position])
        if err.call == "step":
            where = f"step {self._episode_steps[lane] + 1} of an episode"
        else:
            where = f"{err.call} of an episode"
        failure = HostEnvError(
            f"--env {self.env_id}: {err.what} in {err.call}() "
            f"({where}; {self.host_steps} env steps on the host so far)"
        )
        with _FAILURES_LOCK:
            _FAILURES.append(failure)
        return failure

    def _run(self, calls: list[Call]) -> list:
        try:
            return self._envs.run(calls)
        except EnvCallError as err:
            raise self._fail(calls, err) from err

    def _check_open(self) -> None:
        if self._closed:  # e.g. a program still running after Ctrl-C ended its run
            raise HostEnvError(f"--env {self.env_id}: its envs were closed")

    def _start_episode(self, lane: int | None = None) -> tuple[int, int]:
        """`(lane, serial)` of a new episode, in `lane` or in a free (or new) one."""
        if lane is None:
            if self._free:
                lane = self._free.pop()
            else:
                lane = len(self._serials)
                self._envs.add()
                self._serials.append(0)
                self._running.append(False)
                self._episode_steps.append(0)
        self._serials[lane] = (self._serials[lane] + 1) % 2**31
        self._episode_steps[lane] = 0
        self._running[lane] = True
        return lane, self._serials[lane]

    def _actions(self, actions: np.ndarray, n: int) -> list:
        space = self._action_space
        if isinstance(space, gymnasium.spaces.Discrete):
            return (np.asarray(actions).reshape(n).astype(np.int64) + int(space.start)).tolist()
        rows = np.asarray(actions, space.dtype).reshape(n, *space.shape)
        return list(rows)

    def reset(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A new episode per key (`[..., 2]`): `(obs [..., obs_dim], handles [..., 2])`."""
        batch = keys.shape[:-1]
        seeds = _seeds(keys)
        obs = np.zeros((len(seeds), self.obs_dim), np.float32)
        handles = np.zeros((len(seeds), 2), np.int32)
        with self._lock:
            self._check_open()
            calls = []
            for i, seed in enumerate(seeds):
                handles[i] = lane, _ = self._start_episode()
                calls.append(("reset", lane, seed))
            for i, first in enumerate(self._run(calls)):
                obs[i] = first
        return obs.reshape(*batch, self.obs_dim), handles.reshape(*batch, 2)

    def step(
        self, handles: np.ndarray, actions: np.ndarray, reset_keys: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """One step of every live episode of `handles` (`[..., 2]`) with its action.

        Returns `(obs, handles, rewards, terminated, truncated, lost)`, leading axes those
        of `handles`. A handle with no live episode is skipped (zeros, terminated). With
        `reset_keys` (`step`'s auto-reset), an episode that ended is reset in its lane
        (`obs` is then the new episode's first observation and `final_obs` the last of
        the old one), and a lost handle (a run resumed in a new process) starts a new
        episode reported as truncated (`lost` True).
        """
        batch = handles.shape[:-1]
        flat = np.asarray(handles).reshape(-1, 2)
        n = len(flat)
        auto_reset = reset_keys is not None
        seeds = _seeds(reset_keys) if auto_reset else [None] * n
        obs = np.zeros((n, self.obs_dim), np.float32)
        final_obs = np.zeros((n, self.obs_dim), np.float32)
        out_handles = flat.copy()
        rewards = np.zeros(n, np.float32)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        lost = np.zeros(n, bool)
        with self._lock:
            self._check_open()
            serials, running, lanes = self._serials, self._running, len(self._serials)
            todo, calls = [], []
            for i, (lane, serial, action) in enumerate(
                zip(
                    flat[:, 0].tolist(), flat[:, 1].tolist(), self._actions(actions, n), strict=True
                )
            ):
                if 0 <= lane < lanes and serials[lane] == serial and running[lane]:
                    calls.append(("step", lane, action, seeds[i]))
                elif auto_reset:
                    out_handles[i] = lane, _ = self._start_episode()
                    calls.append(("reset", lane, seeds[i]))
                    truncated[i] = lost[i] = True
                else:
                    terminated[i] = True
                    continue
                todo.append(i)
            for i, call, result in zip(todo, calls, self._run(calls), strict=True):
                if call[0] == "reset":
                    obs[i] = result
                    continue
                lane = call[1]
                next_obs, reward, term, trunc, first = result
                self.host_steps += 1
                self._episode_steps[lane] += 1
                obs[i] = final_obs[i] = next_obs
                rewards[i], terminated[i], truncated[i] = reward, term, trunc and not term
                if term or trunc:
                    if auto_reset:  # reset in its lane by the same call
                        obs[i] = first
                        out_handles[i, 1] = self._start_episode(lane)[1]
                    else:
                        running[lane] = False
                        self._free.append(lane)

        def shaped(x: np.ndarray) -> np.ndarray:
            return x.reshape(*batch, *x.shape[1:])

        results = (obs, out_handles, rewards, terminated, truncated, lost)
        if auto_reset:
            results += (final_obs,)
        return tuple(shaped(x) for x in results)

    def close(self) -> None:
        """Close the envs (async: end the workers); the pool takes no calls after this."""
        with self._lock:
            self._closed = True
            self._envs.close()


FAST_CALLBACKS = buffer_callback is not None
"""Call the host through `buffer_callback` on CPU (else, and with this False: through
`jax.pure_callback`, the plain path the tests compare it with)."""


def host_call(fn: Callable[..., tuple], shapes: tuple, *args: jax.Array) -> tuple:
    """`fn(*numpy args) -> tuple of numpy arrays` called on the host from compiled code, one
    call for a whole vmapped batch (`vmap_method="broadcast_all"`).

    `jax.pure_callback` copies every argument into a JAX array before calling `fn` (about
    10 us an argument on CPU); `buffer_callback` hands `fn` views of XLA's own buffers and
    takes its results by writing into the output buffers, for about 3 us a call.
    """
    if FAST_CALLBACKS and jax.default_backend() == "cpu":

        def in_place(ctx: Any, outs: tuple, *ins: Any) -> None:
            for out, result in zip(outs, fn(*(np.asarray(x) for x in ins)), strict=True):
                np.asarray(out)[...] = result

        return tuple(buffer_callback(in_place, shapes, vmap_method="broadcast_all")(*args))
    return jax.pure_callback(fn, shapes, *args, vmap_method="broadcast_all")


def close_host_envs(env: Any) -> None:
    """Close the Gymnasium envs of `env` if it steps them on the host (async: end its worker
    processes); any other env is left alone."""
    pool = getattr(env, "pool", None)  # through wrappers such as `ClipActions`
    if isinstance(pool, HostEnvPool):
        pool.close()


def _raw_key(key: jax.Array) -> jax.Array:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


class HostEnv(environment.Environment):
    """A Gymnasium env behind gymnax's interface, stepped on the host (module docstring)."""

    def __init__(self, env_id: str, gym_id: str, probe: Any, vector_mode: str = "sync"):
        super().__init__()
        self.env_id, self.gym_id = env_id, gym_id
        self.limit = probe.spec.max_episode_steps
        self._obs_space, self._action_space = probe.observation_space, probe.action_space
        self.obs_dim = int(math.prod(self._obs_space.shape))
        gym_spec = probe.spec
        if vector_mode == "async":
            try:
                WorkerEnvs.check_sendable(gym_spec)
            except (pickle.PicklingError, TypeError, AttributeError) as err:
                raise EvoacError(
                    f"--vector-mode async: --env {env_id} cannot be sent to a worker process "
                    f"({err}); register it with an importable entry point ('module:Class')"
                ) from None
            envs = WorkerEnvs(gym_spec)
        else:
            envs = LocalEnvs(gym_spec)
        self.vector_mode = vector_mode
        self.pool = HostEnvPool(env_id, envs, self.obs_dim, self._action_space)
        if not any(isinstance(f, _QuietHostEnvErrors) for f in _CALLBACK_LOGGER.filters):
            _CALLBACK_LOGGER.addFilter(_QuietHostEnvErrors())

    @classmethod
    def make(cls, env_id: str, vector_mode: str = "sync") -> tuple[HostEnv, environment.EnvParams]:
        """`(env, env_params)` of `gymnasium/ID` (an `EnvFactory`), its envs stepped in this
        process (`sync`) or in worker processes (`async`)."""
        if vector_mode not in VECTOR_MODES:
            raise EvoacError(f"--vector-mode={vector_mode} is not one of {', '.join(VECTOR_MODES)}")
        gym_id = env_id[len(PREFIX) :]
        probe = make_gymnasium(gym_id)
        try:
            env = cls(env_id, gym_id, probe, vector_mode)
        finally:
            probe.close()
        return env, env.default_params

    @property
    def name(self) -> str:
        return self.env_id

    @property
    def default_params(self) -> environment.EnvParams:
        return environment.EnvParams(max_steps_in_episode=self.limit)

    @property
    def num_actions(self) -> int:
        space = self._action_space
        return int(space.n) if isinstance(space, gymnasium.spaces.Discrete) else 0

    def observation_space(self, params: Any) -> spaces.Box:
        low, high = (
            np.asarray(b, np.float32).reshape(-1)
            for b in (self._obs_space.low, self._obs_space.high)
        )
        return spaces.Box(low, high, (self.obs_dim,), jnp.float32)

    def action_space(self, params: Any) -> Any:
        space = self._action_space
        if isinstance(space, gymnasium.spaces.Discrete):
            return spaces.Discrete(int(space.n))
        return spaces.Box(
            np.asarray(space.low, np.float32), np.asarray(space.high, np.float32), space.shape
        )

    def _obs_shape(self) -> jax.ShapeDtypeStruct:
        return jax.ShapeDtypeStruct((self.obs_dim,), jnp.float32)

    def reset_env(self, key: jax.Array, params: Any) -> tuple[jax.Array, HostEnvState]:
        shapes = (self._obs_shape(), jax.ShapeDtypeStruct((2,), jnp.int32))
        obs, handle = host_call(self.pool.reset, shapes, _raw_key(key))
        return obs, HostEnvState(handle, jnp.bool_(False), obs)

    def reset(self, key: jax.Array, params: Any = None) -> tuple[jax.Array, HostEnvState]:
        return self.reset_env(key, params)

    def _step_shapes(self) -> tuple:
        flag = jax.ShapeDtypeStruct((), jnp.bool_)
        handle = jax.ShapeDtypeStruct((2,), jnp.int32)
        return self._obs_shape(), handle, jax.ShapeDtypeStruct((), jnp.float32), flag, flag, flag

    def step_env(
        self, key: jax.Array, state: HostEnvState, action: jax.Array, params: Any
    ) -> tuple[jax.Array, HostEnvState, jax.Array, jax.Array, dict]:
        obs, handle, reward, terminated, truncated, _ = host_call(
            self.pool.step, self._step_shapes(), state.handle, action
        )
        return obs, HostEnvState(handle, truncated, obs), reward, terminated, {}

    def step(
        self, key: jax.Array, state: HostEnvState, action: jax.Array, params: Any = None
    ) -> tuple[jax.Array, HostEnvState, jax.Array, jax.Array, jax.Array, dict]:
        """gymnax's auto-resetting step, done on the host: a finished episode's lane starts
        the next episode in the same call (`info["final_observation"]`: its last one)."""
        _, reset_key = jax.random.split(_raw_key(key))
        shapes = (*self._step_shapes(), self._obs_shape())
        obs, handle, reward, terminated, truncated, lost, final_obs = host_call(
            self.pool.step, shapes, state.handle, action, reset_key
        )
        # A lost episode ends where it was: its value is bootstrapped from its last observation.
        final_obs = jnp.where(lost, state.obs, final_obs)
        info = {"terminated": terminated, "truncated": truncated, "final_observation": final_obs}
        state = HostEnvState(handle, truncated, obs)
        return obs, state, reward, terminated, truncated, info

    def is_truncated(self, state: HostEnvState, params: Any) -> jax.Array:
        return state.truncated

    def close(self) -> None:
        """Close its envs (async: end its worker processes); it takes no calls after this."""
        self.pool.close()
