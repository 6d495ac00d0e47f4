"""What the actor-critic learners (`a2c.A2C`, `ppo.PPO`) share: their networks, the `Learner`
members that only read or replace actor, critic and observation statistics, the optimiser's
gradient clip and the `obs_norm` update after each step.

A learner built on `ActorCriticLearner` keeps `actor_params` and `critic_params` in its state
(a flax `struct.PyTreeNode`) and writes `init_from_actor`, `with_actor`, `step` and its
`step_range`; everything else here.
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax
import optax

from evoac import distributions, exploration, networks
from evoac.envs import env_dims


class ActorCriticLearner:
    """An actor and a critic over one env, built from a config with the actor-critic fields
    (`actor_hidden`, `critic_hidden`, `activation`, `obs_norm`, the action and init settings).

    `actor_scores(params, obs, actions)` and `critic_batch(params, obs)` are the update's
    forward passes (a gradient through flax's `apply` is slower).
    """

    name: ClassVar[str]
    config_cls: ClassVar[type]

    def __init__(self, config: Any, env: Any, env_params: Any, horizon: int):
        self.config = config
        self.env, self.env_params, self.horizon = env, env_params, horizon
        self.obs_dim, self.num_actions = env_dims(env, env_params)
        self.distribution = distributions.for_env(env, env_params, config)
        self.actor, self.critic = networks.actor_and_critic(config, self.distribution)
        self.actor_scores = self.distribution.log_prob_and_entropy_fn(self.actor)
        self.critic_batch = networks.batch_apply(self.critic)

    def clipped(self, base: optax.GradientTransformation) -> optax.GradientTransformation:
        """`base` after a clip of the gradient's global norm at `max_grad_norm` (0: none)."""
        if self.config.max_grad_norm > 0:
            return optax.chain(optax.clip_by_global_norm(self.config.max_grad_norm), base)
        return base

    def init(self, key: jax.Array) -> Any:
        actor_key, rest_key = jax.random.split(key)
        actor_params = networks.init_params(self.actor, actor_key, self.obs_dim)
        return self.init_from_actor(actor_params, rest_key)

    def init_from_actor(self, actor_params: Any, key: jax.Array) -> Any:
        raise NotImplementedError

    def policy_params(self, state: Any) -> Any:
        return state.actor_params

    def actor_params(self, state: Any) -> Any:
        return state.actor_params

    def with_obs_stats(self, state: Any, stats: Any) -> Any:
        """`state` with the observation statistics of actor and critic (shared) replaced."""
        return state.replace(
            actor_params=exploration.set_obs_stats(state.actor_params, stats),
            critic_params=exploration.set_obs_stats(state.critic_params, stats),
        )

    def fold_obs(self, state: Any, stats: Any, obs: jax.Array, valid: jax.Array) -> Any:
        """With `obs_norm`: `state`'s statistics set to `stats`, the ones the batch was sampled
        (and the update computed) with, updated by the batch's valid observations."""
        if not self.config.obs_norm:
            return state
        moments = exploration.batch_moments(obs, valid)
        return self.with_obs_stats(state, exploration.update_obs_stats(stats, moments))
