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
import threading
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from evoac.envs import specs
from evoac.envs.specs import EnvSpec, EvoacError

PREFIX = "gymnasium/"
"""`--env gymnasium/ID` steps Gymnasium's `ID` on the host."""


class HostEnvError(EvoacError):
    """An exception raised inside a host env's `reset` or `step`, in one line."""


class HostEnvState(struct.PyTreeNode):
    handle: jax.Array  # int32[2]: (lane, episode serial) in the pool
    truncated: jax.Array  # bool: the last step hit the time limit (and did not terminate)
    obs: jax.Array  # the last observation: where a lost episode ends (see `HostEnv.step`)


def _make(gym_id: str) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. CartPole-v0 "is out of date"
        return gymnasium.make(gym_id, disable_env_checker=True)


def gymnasium_spec(env_id: str) -> EnvSpec:
    """The `EnvSpec` of `gymnasium/ID`: horizon from Gymnasium's time limit, thresholds from
    evoac's env of the same id where there is one, else Gymnasium's `reward_threshold` (none:
    never hit, never solved)."""
    gym_id = env_id[len(PREFIX) :]
    try:
        env = _make(gym_id)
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
        factory=lambda: HostEnv.make(env_id),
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


def host_env_failure(err: BaseException) -> HostEnvError | None:
    """The host env error that aborted a compiled program with `err`, if one did (and it is
    then forgotten)."""
    with _FAILURES_LOCK:
        if not _FAILURES or "CpuCallback error" not in str(err):
            return None
        failure = _FAILURES[-1]
        _FAILURES.clear()
        return failure


def _seed(key: np.ndarray) -> int:
    """A Gymnasium seed from a raw JAX key (uint32[2])."""
    return (int(key[0]) << 32) | int(key[1])


class HostEnvPool:
    """The Gymnasium envs of one `HostEnv`, one per lane, and the episode each one runs."""

    def __init__(self, env_id: str, make: Callable[[], Any], obs_dim: int, action_space: Any):
        self.env_id, self._make = env_id, make
        self.obs_dim, self._action_space = obs_dim, action_space
        self._envs: list[Any] = []
        self._serials: list[int] = []
        self._running: list[bool] = []  # an episode is in progress
        self._episode_steps: list[int] = []
        self._free: list[int] = []  # lanes with no episode in progress
        self.host_steps = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._envs)

    def _fail(self, call: str, lane: int, err: Exception) -> HostEnvError:
        self._running[lane] = False  # the env may be broken: its lane is never reused
        if call == "reset":
            where = "reset of an episode"
        else:
            where = f"step {self._episode_steps[lane] + 1} of an episode"
        failure = HostEnvError(
            f"--env {self.env_id}: the env raised {type(err).__name__}: {err} in {call}() "
            f"({where}; {self.host_steps} env steps on the host so far)"
        )
        with _FAILURES_LOCK:
            _FAILURES.append(failure)
        return failure

    def _new_episode(self, key: np.ndarray, lane: int | None = None) -> tuple[np.ndarray, int]:
        if lane is None:
            if self._free:
                lane = self._free.pop()
            else:
                lane = len(self._envs)
                self._envs.append(self._make())
                self._serials.append(0)
                self._running.append(False)
                self._episode_steps.append(0)
        self._serials[lane] = (self._serials[lane] + 1) % 2**31
        self._episode_steps[lane] = 0
        try:
            obs, _ = self._envs[lane].reset(seed=_seed(key))
        except Exception as err:
            raise self._fail("reset", lane, err) from err
        self._running[lane] = True
        return np.asarray(obs, np.float32).reshape(-1), lane

    def _action(self, action: np.ndarray) -> Any:
        space = self._action_space
        if isinstance(space, gymnasium.spaces.Discrete):
            return int(action) + int(space.start)
        return np.asarray(action, space.dtype).reshape(space.shape)

    def reset(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A new episode per key (`[..., 2]`): `(obs [..., obs_dim], handles [..., 2])`."""
        batch = keys.shape[:-1]
        flat = np.asarray(keys).reshape(-1, 2)
        obs = np.zeros((len(flat), self.obs_dim), np.float32)
        handles = np.zeros((len(flat), 2), np.int32)
        with self._lock:
            for i, key in enumerate(flat):
                obs[i], lane = self._new_episode(key)
                handles[i] = lane, self._serials[lane]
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
        actions = np.asarray(actions).reshape(len(flat), *np.shape(actions)[len(batch) :])
        auto_reset = reset_keys is not None
        keys = np.asarray(reset_keys).reshape(-1, 2) if auto_reset else None
        n = len(flat)
        obs = np.zeros((n, self.obs_dim), np.float32)
        final_obs = np.zeros((n, self.obs_dim), np.float32)
        out_handles = flat.copy()
        rewards = np.zeros(n, np.float32)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        lost = np.zeros(n, bool)
        with self._lock:
            for i, (lane, serial) in enumerate(flat):
                lane = int(lane)
                live = (
                    0 <= lane < len(self._envs)
                    and self._serials[lane] == serial
                    and self._running[lane]
                )
                if not live:
                    if auto_reset:
                        obs[i], new_lane = self._new_episode(keys[i])
                        out_handles[i] = new_lane, self._serials[new_lane]
                        truncated[i] = lost[i] = True
                    else:
                        terminated[i] = True
                    continue
                try:
                    step = self._envs[lane].step(self._action(actions[i]))
                except Exception as err:
                    raise self._fail("step", lane, err) from err
                self.host_steps += 1
                self._episode_steps[lane] += 1
                next_obs, reward, term, trunc, _ = step
                obs[i] = final_obs[i] = np.asarray(next_obs, np.float32).reshape(-1)
                rewards[i], terminated[i], truncated[i] = reward, term, trunc and not term
                if term or trunc:
                    self._running[lane] = False
                    if auto_reset:
                        obs[i], _ = self._new_episode(keys[i], lane)
                        out_handles[i, 1] = self._serials[lane]
                    else:
                        self._free.append(lane)

        def shaped(x: np.ndarray) -> np.ndarray:
            return x.reshape(*batch, *x.shape[1:])

        results = (obs, out_handles, rewards, terminated, truncated, lost)
        if auto_reset:
            results += (final_obs,)
        return tuple(shaped(x) for x in results)

    def close(self) -> None:
        with self._lock:
            for env in self._envs:
                env.close()
            self._envs.clear()


def _raw_key(key: jax.Array) -> jax.Array:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


class HostEnv(environment.Environment):
    """A Gymnasium env behind gymnax's interface, stepped on the host (module docstring)."""

    def __init__(self, env_id: str, gym_id: str, probe: Any):
        super().__init__()
        self.env_id, self.gym_id = env_id, gym_id
        self.limit = probe.spec.max_episode_steps
        self._obs_space, self._action_space = probe.observation_space, probe.action_space
        self.obs_dim = int(math.prod(self._obs_space.shape))
        self.pool = HostEnvPool(env_id, lambda: _make(gym_id), self.obs_dim, self._action_space)
        if not any(isinstance(f, _QuietHostEnvErrors) for f in _CALLBACK_LOGGER.filters):
            _CALLBACK_LOGGER.addFilter(_QuietHostEnvErrors())

    @classmethod
    def make(cls, env_id: str) -> tuple[HostEnv, environment.EnvParams]:
        """`(env, env_params)` of `gymnasium/ID` (an `EnvFactory`)."""
        gym_id = env_id[len(PREFIX) :]
        probe = _make(gym_id)
        try:
            env = cls(env_id, gym_id, probe)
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
        obs, handle = jax.pure_callback(
            self.pool.reset, shapes, _raw_key(key), vmap_method="broadcast_all"
        )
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
        obs, handle, reward, terminated, truncated, _ = jax.pure_callback(
            self.pool.step, self._step_shapes(), state.handle, action,
            vmap_method="broadcast_all",
        )  # fmt: skip
        return obs, HostEnvState(handle, truncated, obs), reward, terminated, {}

    def step(
        self, key: jax.Array, state: HostEnvState, action: jax.Array, params: Any = None
    ) -> tuple[jax.Array, HostEnvState, jax.Array, jax.Array, jax.Array, dict]:
        """gymnax's auto-resetting step, done on the host: a finished episode's lane starts
        the next episode in the same call (`info["final_observation"]`: its last one)."""
        _, reset_key = jax.random.split(_raw_key(key))
        shapes = (*self._step_shapes(), self._obs_shape())
        obs, handle, reward, terminated, truncated, lost, final_obs = jax.pure_callback(
            self.pool.step, shapes, state.handle, action, reset_key,
            vmap_method="broadcast_all",
        )  # fmt: skip
        # A lost episode ends where it was: its value is bootstrapped from its last observation.
        final_obs = jnp.where(lost, state.obs, final_obs)
        info = {"terminated": terminated, "truncated": truncated, "final_observation": final_obs}
        state = HostEnvState(handle, truncated, obs)
        return obs, state, reward, terminated, truncated, info

    def is_truncated(self, state: HostEnvState, params: Any) -> jax.Array:
        return state.truncated

    def close(self) -> None:
        self.pool.close()
