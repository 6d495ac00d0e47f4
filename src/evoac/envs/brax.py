"""Brax environments behind gymnax's interface: `--env brax/NAME[@BACKEND]`.

`BraxEnv` wraps one Brax env (`brax.envs.get_environment`) as a gymnax `Environment`, so every
algorithm, rollout and evaluation runs on it unchanged and in JAX (there is no Gymnasium
twin). Brax's `done` is the natural end of an episode (`terminated`: the pole fell, the hopper
is unhealthy); the time limit is gymnax's, `horizon` steps (`truncated`), kept apart.

The specs are registered whether or not Brax is installed, so `evoac list` shows them;
Brax is imported only when an env is built (the `brax` extra), never by importing evoac.
`brax/NAME` steps Brax's `positional` pipeline; `brax/NAME@BACKEND` picks another of
`BACKENDS`. Each id is its own task in results and comparisons: the pipelines differ in
their physics, so their returns are not interchangeable.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from evoac.envs.specs import EnvSpec
from evoac.errors import EvoacError

PREFIX = "brax/"
"""`--env brax/NAME` steps Brax's NAME."""
DEFAULT_BACKEND = "positional"
BACKENDS = ("positional", "generalized", "spring", "mjx")
"""Brax's physics pipelines (`brax.envs.base.PipelineEnv`); the first is the default."""
HORIZON = 1000
"""Brax's default `episode_length` (`brax.envs.create`, its training pipelines), every env."""
INSTALL_HINT = "pip install 'evoac[brax]' (in a clone: pip install -e '.[brax]')"

# name: (action dimensions, solve score, description). Gymnasium's reward_threshold of
# InvertedPendulum (950 of the 1000 a 1000-step episode can earn) is the one documented solve
# score that carries over to Brax's task; the others report returns only (never "solved").
_ENVS = {
    "inverted_pendulum": (1, 950.0, "cart-pole with a continuous force"),
    "inverted_double_pendulum": (1, math.inf, "two-link pole on a cart"),
    "reacher": (2, math.inf, "two-joint arm reaching for a target"),
    "hopper": (3, math.inf, "one-legged hopping forward"),
    "halfcheetah": (6, math.inf, "planar cheetah running forward"),
    "ant": (8, math.inf, "four-legged ant walking forward"),
}


def brax_installed() -> bool:
    """Whether Brax can be imported (the `brax` extra), without importing it."""
    return importlib.util.find_spec("brax") is not None


def _import_brax_envs(env_id: str) -> Any:
    if not brax_installed():
        raise EvoacError(f"--env {env_id} needs Brax, the brax extra: {INSTALL_HINT}")
    # mujoco's MJX prints that the optional warp GPU kernels are missing; Brax warns that it
    # is no longer maintained. Neither says anything about the CPU pipelines used here.
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import envs
    return envs


class BraxEnvState(struct.PyTreeNode):
    brax_state: Any  # brax.envs.State: the pipeline state, obs, reward, done, metrics, info
    time: jax.Array  # steps taken in this episode (gymnax's time limit reads it)


class BraxEnv(environment.Environment):
    """One Brax env with gymnax's `reset_env`, `step_env` and spaces; actions in [-1, 1]."""

    def __init__(self, env_id: str, name: str, backend: str):
        envs = _import_brax_envs(env_id)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Brax's "not actively being maintained"
            self._env = envs.get_environment(name, backend=backend)
        self.env_id, self.backend = env_id, backend

    @property
    def name(self) -> str:
        return self.env_id

    @property
    def default_params(self) -> environment.EnvParams:
        return environment.EnvParams(max_steps_in_episode=HORIZON)

    @property
    def num_actions(self) -> int:
        return int(self._env.action_size)

    def _gymnax_state(self, brax_state: Any, time: jax.Array) -> BraxEnvState:
        # Brax sets some rewards as Python floats (weakly typed); a scan's carry needs the
        # same types at every step.
        brax_state = brax_state.replace(
            reward=jnp.asarray(brax_state.reward, jnp.float32),
            done=jnp.asarray(brax_state.done, jnp.float32),
        )
        return BraxEnvState(brax_state=brax_state, time=time)

    def reset_env(self, key: jax.Array, params: environment.EnvParams) -> tuple:
        brax_state = self._env.reset(key)
        return brax_state.obs, self._gymnax_state(brax_state, jnp.int32(0))

    def step_env(
        self,
        key: jax.Array,
        state: BraxEnvState,
        action: jax.Array,
        params: environment.EnvParams,
    ) -> tuple:
        brax_state = self._env.step(state.brax_state, action)  # Brax's step is deterministic
        state = self._gymnax_state(brax_state, state.time + 1)
        terminated = state.brax_state.done > 0.5
        return brax_state.obs, state, state.brax_state.reward, terminated, {}

    def action_space(self, params: environment.EnvParams | None = None) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (self.num_actions,), jnp.float32)

    def observation_space(self, params: environment.EnvParams | None = None) -> spaces.Box:
        return spaces.Box(-jnp.inf, jnp.inf, (int(self._env.observation_size),), jnp.float32)


def _spec(name: str, backend: str) -> EnvSpec:
    action_dims, solve_score, text = _ENVS[name]
    env_id = PREFIX + name + ("" if backend == DEFAULT_BACKEND else f"@{backend}")
    solve = "; Gymnasium's solve score" if math.isfinite(solve_score) else ""
    return EnvSpec(
        env_id,
        None,
        HORIZON,
        solve_score,
        solve_score,
        f"Brax {name}, {text} ({action_dims} action{'s' * (action_dims > 1)}), {backend} "
        f"physics{solve}",
        action_space="continuous",
        action_dims=action_dims,
        factory=lambda: _make(env_id, name, backend),
    )


def _make(env_id: str, name: str, backend: str) -> tuple[BraxEnv, environment.EnvParams]:
    env = BraxEnv(env_id, name, backend)
    return env, env.default_params


BRAX_SPECS = {spec.id: spec for spec in (_spec(name, DEFAULT_BACKEND) for name in _ENVS)}
"""The `brax/NAME` specs (positional backend), registered in `evoac.envs.ENV_SPECS`."""


def brax_spec(env_id: str) -> EnvSpec:
    """The spec of `brax/NAME@BACKEND`; a one-line EvoacError for an unknown name or backend."""
    name, at, backend = env_id[len(PREFIX) :].partition("@")
    backend = backend if at else DEFAULT_BACKEND
    if name not in _ENVS:
        raise EvoacError(
            f"unknown Brax environment {env_id!r}; valid: {', '.join(BRAX_SPECS)} "
            f"(@BACKEND picks the physics: {', '.join(BACKENDS)})"
        )
    if backend not in BACKENDS:
        raise EvoacError(
            f"--env {env_id}: unknown Brax backend {backend!r}; valid: {', '.join(BACKENDS)} "
            f"({DEFAULT_BACKEND}, the default, when the id has no @BACKEND)"
        )
    return _spec(name, backend)
