"""Episodic advantage actor-critic, as in the paper (section 2.1).

Each iteration samples `episodes_per_update` whole episodes from the current policy, computes
discounted Monte-Carlo returns, uses `advantage = return - V(s)` (the value baseline has one
hidden layer of 10 ReLU units in the paper), and takes one Adam step on

    actor:  -mean_t[log pi(a_t|s_t) * advantage_t] - entropy_coef * entropy
    critic: value_coef * mean_t[(return_t - V(s_t))^2]

Choices where the paper is silent (all options): the actor has one hidden layer of 32 ReLU
units; losses average over the valid steps of the batch (not sums); advantages are not
normalised; the actor and critic have separate Adam optimisers; no bootstrap at truncation
(the paper's Monte-Carlo return), `bootstrap_truncation=True` adds gamma * V(s_T) there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from evoac import distributions, exploration, networks
from evoac.algorithm import (
    EXPLORE_FINAL_OBS,
    LOSSES,
    TRAIN_EPISODES,
    TRAIN_RETURN_MAX,
    TRAIN_RETURN_MEAN,
    TRAIN_STEPS,
)
from evoac.config import option
from evoac.distributions import ActionSettings
from evoac.envs import Trajectory, env_dims, rollout
from evoac.exploration import ObsNormSettings


@dataclass(frozen=True)
class A2CConfig(ActionSettings, ObsNormSettings):
    actor_hidden: tuple[int, ...] = option((32,), "actor hidden layer sizes", low=1)
    critic_hidden: tuple[int, ...] = option((10,), "critic hidden layer sizes (paper: 10)", low=1)
    activation: str = option("relu", "hidden activation", choices=("relu", "tanh"))
    gamma: float = option(0.99, "discount factor", low=0.0, high=1.0, batchable=True)
    actor_lr: float = option(
        0.01, "actor Adam learning rate", low=0.0, low_open=True, batchable=True
    )
    critic_lr: float = option(
        0.01, "critic Adam learning rate", low=0.0, low_open=True, batchable=True
    )
    episodes_per_update: int = option(1, "episodes sampled per gradient update", low=1)
    entropy_coef: float = option(0.0, "weight of the policy entropy bonus", low=0.0, batchable=True)
    value_coef: float = option(
        1.0, "weight of the value loss", low=0.0, low_open=True, batchable=True
    )
    normalize_advantages: bool = option(False, "standardise advantages within a batch")
    bootstrap_truncation: bool = option(False, "bootstrap V(s_T) when the time limit cuts")
    max_grad_norm: float = option(0.0, "global gradient-norm clip (0: no clip)", low=0.0)


class A2CState(struct.PyTreeNode):
    actor_params: Any
    critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any


def discounted_returns(
    rewards: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float,
    bootstrap_values: jax.Array | None = None,
) -> jax.Array:
    """Discounted Monte-Carlo return of every step of one padded episode.

    `G_t = r_t + gamma * G_{t+1}`, cut at the episode's end (`terminated` or `truncated`, at
    its last step); at `truncated` the tail is `gamma * bootstrap_values[t]` when given (V of
    the next observation), else zero. Steps after the end carry zero rewards, so their returns
    are zero and ignored. As one episode has one end, `G = D @ r` with the upper-triangular
    `D[t, k] = gamma**(k - t)` (the tail added to the last reward): one matrix product, where
    a reverse scan would run `horizon` sequential steps.
    """
    horizon = rewards.shape[-1]
    if bootstrap_values is not None:
        tails = jnp.where(truncated & ~terminated, bootstrap_values, 0.0)
        rewards = rewards + gamma * tails
    offsets = np.arange(horizon)[None, :] - np.arange(horizon)[:, None]  # k - t
    if isinstance(gamma, jax.Array):  # a batched trial's own gamma (`runner.batched`)
        discounts = jnp.where(offsets >= 0, gamma ** np.maximum(offsets, 0), 0.0)
    else:  # the powers in float64, rounded once
        discounts = np.where(offsets >= 0, float(gamma) ** np.maximum(offsets, 0), 0.0)
    return rewards @ jnp.asarray(discounts.T, dtype=rewards.dtype)


class A2C:
    """A2C learner (an `evoac.algorithm.Learner`): static settings here, all changing data in
    `A2CState`; `step` is one update."""

    name: ClassVar[str] = "a2c"
    config_cls: ClassVar[type] = A2CConfig

    def __init__(self, config: A2CConfig, env: Any, env_params: Any, horizon: int):
        self.config = config
        self.env, self.env_params, self.horizon = env, env_params, horizon
        self.obs_dim, self.num_actions = env_dims(env, env_params)
        self.distribution = distributions.for_env(env, env_params, config)
        self.actor, self.critic = networks.actor_and_critic(config, self.distribution)
        # The update's forward passes (a gradient through flax's `apply` is slower).
        self.actor_scores = self.distribution.log_prob_and_entropy_fn(self.actor)
        self.critic_batch = networks.batch_apply(self.critic)
        self.actor_opt = self._optimizer(config.actor_lr)
        self.critic_opt = self._optimizer(config.critic_lr)
        self.episodes_per_update = config.episodes_per_update
        self.episodes_per_iteration = config.episodes_per_update
        self.parallel_episodes = config.episodes_per_update  # side by side in a rollout
        self.episode_sources = ("a2c_episode",)

    def _optimizer(self, lr: float) -> optax.GradientTransformation:
        if self.config.max_grad_norm > 0:
            return optax.chain(optax.clip_by_global_norm(self.config.max_grad_norm), optax.adam(lr))
        return optax.adam(lr)

    def init(self, key: jax.Array) -> A2CState:
        actor_key, critic_key = jax.random.split(key)
        actor_params = networks.init_params(self.actor, actor_key, self.obs_dim)
        return self.init_from_actor(actor_params, critic_key)

    def init_from_actor(self, actor_params: Any, critic_key: jax.Array) -> A2CState:
        """A fresh critic and optimisers around given actor parameters (used by the hybrids)."""
        critic_params = networks.init_params(self.critic, critic_key, self.obs_dim)
        return A2CState(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt_state=self.actor_opt.init(actor_params),
            critic_opt_state=self.critic_opt.init(critic_params),
        )

    def policy_params(self, state: A2CState) -> Any:
        return state.actor_params

    def actor_params(self, state: A2CState) -> Any:
        return state.actor_params

    def with_actor(
        self, state: A2CState, actor_params: Any, reset_optimizer: bool = False
    ) -> A2CState:
        """`state` with its actor replaced; its Adam moments kept unless `reset_optimizer`."""
        state = state.replace(actor_params=actor_params)
        if reset_optimizer:
            state = state.replace(actor_opt_state=self.actor_opt.init(actor_params))
        return state

    def sample_episodes(self, actor_params: Any, key: jax.Array, num_episodes: int) -> Trajectory:
        """`num_episodes` episodes of the stochastic policy, batched on a leading axis."""

        def policy(obs, k):
            return self.distribution.act(self.actor, actor_params, obs, k, greedy=False)

        keys = jax.random.split(key, num_episodes)
        return jax.vmap(lambda k: rollout(self.env, self.env_params, policy, k, self.horizon))(keys)

    def log_prob_and_entropy(
        self, actor_params: Any, obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """`log pi(a|s)` of the actions taken, and the policy's entropy, at every step
        (through the distribution's fast path: `log_prob_and_entropy_fn`)."""
        return self.actor_scores(actor_params, obs, actions)

    def losses(self, actor_params: Any, critic_params: Any, batch: Trajectory) -> tuple:
        cfg = self.config
        values = self.critic_batch(critic_params, batch.obs)[..., 0]
        bootstrap = None
        if cfg.bootstrap_truncation:
            bootstrap = jax.lax.stop_gradient(
                self.critic_batch(critic_params, batch.next_obs)[..., 0]
            )
        returns = jax.vmap(
            discounted_returns, in_axes=(0, 0, 0, None, 0 if bootstrap is not None else None)
        )(batch.rewards, batch.terminated, batch.truncated, cfg.gamma, bootstrap)
        mask = batch.valid.astype(jnp.float32)
        count = jnp.maximum(mask.sum(), 1.0)
        advantages = jax.lax.stop_gradient(returns - values)
        if cfg.normalize_advantages:
            mean = (advantages * mask).sum() / count
            std = jnp.sqrt((((advantages - mean) * mask) ** 2).sum() / count)
            advantages = (advantages - mean) / (std + 1e-8)
        taken, entropy = self.log_prob_and_entropy(actor_params, batch.obs, batch.actions)
        policy_loss = -(taken * advantages * mask).sum() / count
        entropy_mean = (entropy * mask).sum() / count
        value_loss = (((returns - values) ** 2) * mask).sum() / count
        actor_loss = policy_loss - cfg.entropy_coef * entropy_mean
        return actor_loss, cfg.value_coef * value_loss, (policy_loss, value_loss, entropy_mean)

    def update(self, state: A2CState, batch: Trajectory) -> tuple[A2CState, dict]:
        """One Adam step of actor and critic on a batch of episodes."""

        def objective(params):
            # One pass for both gradients: the advantages are stop-gradient, so the actor's
            # gradient comes from the actor loss alone and the critic's from the value loss.
            actor_loss, value_loss, aux = self.losses(*params, batch)
            return actor_loss + value_loss, aux

        params = (state.actor_params, state.critic_params)
        (actor_grads, critic_grads), (policy_loss, value_loss, entropy) = jax.grad(
            objective, has_aux=True
        )(params)
        actor_updates, actor_opt_state = self.actor_opt.update(
            actor_grads, state.actor_opt_state, state.actor_params
        )
        critic_updates, critic_opt_state = self.critic_opt.update(
            critic_grads, state.critic_opt_state, state.critic_params
        )
        new_state = A2CState(
            actor_params=optax.apply_updates(state.actor_params, actor_updates),
            critic_params=optax.apply_updates(state.critic_params, critic_updates),
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
        )
        metrics = {
            LOSSES + "policy": policy_loss,
            LOSSES + "value": value_loss,
            LOSSES + "entropy": entropy,
        }
        return new_state, metrics

    def with_obs_stats(self, state: A2CState, stats: Any) -> A2CState:
        """`state` with the observation statistics of actor and critic (shared) replaced."""
        return state.replace(
            actor_params=exploration.set_obs_stats(state.actor_params, stats),
            critic_params=exploration.set_obs_stats(state.critic_params, stats),
        )

    def step(self, state: A2CState, key: jax.Array) -> tuple[A2CState, dict]:
        batch = self.sample_episodes(state.actor_params, key, self.config.episodes_per_update)
        stats = exploration.get_obs_stats(state.actor_params)
        state, metrics = self.update(state, batch)
        if self.config.obs_norm:  # the update used the statistics the batch was sampled with
            moments = exploration.batch_moments(batch.obs, batch.valid)
            state = self.with_obs_stats(state, exploration.update_obs_stats(stats, moments))
        returns = batch.episode_return
        metrics |= {
            TRAIN_RETURN_MEAN: returns.mean(),
            TRAIN_RETURN_MAX: returns.max(),
            TRAIN_EPISODES: jnp.int32(returns.shape[0]),
            TRAIN_STEPS: batch.length.sum(),
            EXPLORE_FINAL_OBS: exploration.final_observations(batch.next_obs, batch.valid),
        }
        return state, metrics
