"""Environments: ids, horizons, thresholds, and whole-episode rollouts inside one `lax.scan`.

Ids match Gymnasium's so a policy trained here can be checked there. `CartPole-v0` is gymnax
CartPole with a 200-step limit: the paper's task.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnax
import jax
import jax.numpy as jnp


class EvoacError(ValueError):
    """Bad user input; the CLI prints its message on one line and exits 2."""


@dataclass(frozen=True)
class EnvSpec:
    """What the rest of evoac needs to know about one environment id."""

    id: str
    gymnax_id: str
    horizon: int
    threshold: float
    """First-hit threshold: a training episode return at or above it counts as a hit."""
    solve_score: float
    """Solved: the 100-episode evaluation mean of the current policy reaches this."""
    description: str


ENV_SPECS: dict[str, EnvSpec] = {
    spec.id: spec
    for spec in (
        EnvSpec("CartPole-v0", "CartPole-v1", 200, 200.0, 195.0, "CartPole, 200-step limit (the paper's)"),
        EnvSpec("CartPole-v1", "CartPole-v1", 500, 500.0, 475.0, "CartPole, 500-step limit"),
        EnvSpec("MountainCar-v0", "MountainCar-v0", 200, -110.0, -110.0, "MountainCar, sparse reward"),
        EnvSpec("Acrobot-v1", "Acrobot-v1", 500, -100.0, -100.0, "Acrobot, swing-up"),
    )
}


def get_env_spec(env_id: str) -> EnvSpec:
    """Return the spec of `env_id`, or raise a one-line EvoacError listing the valid ids."""
    if env_id not in ENV_SPECS:
        raise EvoacError(f"unknown environment {env_id!r}; valid ids: {', '.join(ENV_SPECS)}")
    return ENV_SPECS[env_id]


def make_env(env_id: str) -> tuple[Any, Any, EnvSpec]:
    """Return `(gymnax_env, env_params, spec)`, with the horizon of `env_id` applied."""
    spec = get_env_spec(env_id)
    env, params = gymnax.make(spec.gymnax_id)
    params = params.replace(max_steps_in_episode=spec.horizon)
    return env, params, spec


def env_dims(env: Any, env_params: Any) -> tuple[int, int]:
    """Observation size and number of discrete actions."""
    obs_dim = int(env.observation_space(env_params).shape[0])
    return obs_dim, int(env.action_space(env_params).n)


class Trajectory(NamedTuple):
    """One episode padded to the horizon; `valid[t]` is False after the episode ended."""

    obs: jax.Array  # [T, obs_dim]
    actions: jax.Array  # [T]
    rewards: jax.Array  # [T], zero where not valid
    valid: jax.Array  # [T] bool
    terminated: jax.Array  # [T] bool: natural end at step t
    truncated: jax.Array  # [T] bool: time limit at step t (and not terminated)
    next_obs: jax.Array  # [T, obs_dim]: observation after step t, before any reset

    @property
    def episode_return(self) -> jax.Array:
        return self.rewards.sum(-1)

    @property
    def length(self) -> jax.Array:
        return self.valid.sum(-1).astype(jnp.int32)


PolicyFn = Callable[[jax.Array, jax.Array], jax.Array]
"""`policy(obs, key) -> action` for a single observation."""


def rollout(env: Any, env_params: Any, policy: PolicyFn, key: jax.Array, horizon: int) -> Trajectory:
    """Run one whole episode of `policy` for a fixed `horizon` of scan steps.

    The environment is stepped without auto-reset; steps after the episode ended are computed
    (scan has a fixed length) but masked: zero reward, `valid` False, never counted.
    """
    reset_key, scan_key = jax.random.split(key)
    obs, state = env.reset_env(reset_key, env_params)

    def body(carry, step_key):
        obs, state, done = carry
        policy_key, env_key = jax.random.split(step_key)
        action = policy(obs, policy_key)
        next_obs, next_state, reward, terminated, _ = env.step_env(env_key, state, action, env_params)
        truncated = jnp.logical_and(env.is_truncated(next_state, env_params), ~terminated)
        valid = ~done
        record = (obs, action, reward * valid, valid, terminated & valid, truncated & valid, next_obs)
        now_done = done | terminated | truncated
        return (next_obs, next_state, now_done), record

    _, records = jax.lax.scan(body, (obs, state, jnp.bool_(False)), jax.random.split(scan_key, horizon))
    return Trajectory(*records)


def episode_returns(
    env: Any, env_params: Any, policy: PolicyFn, key: jax.Array, horizon: int, num_episodes: int
) -> tuple[jax.Array, jax.Array]:
    """Run `num_episodes` independent episodes in parallel; return `(returns, lengths)`."""
    trajectories = jax.vmap(lambda k: rollout(env, env_params, policy, k, horizon))(
        jax.random.split(key, num_episodes)
    )
    return trajectories.episode_return, trajectories.length
