"""Advantage actor-critic: the paper's episodic A2C (section 2.1), and SB3's n-step A2C.

Each iteration samples `episodes_per_update` whole episodes from the current policy, computes
discounted Monte-Carlo returns, uses `advantage = return - V(s)` (the value baseline has one
hidden layer of 10 ReLU units in the paper), and takes one Adam step on

    actor:  -mean_t[log pi(a_t|s_t) * advantage_t] - entropy_coef * entropy
    critic: value_coef * mean_t[(return_t - V(s_t))^2]

Choices where the paper is silent (all options): the actor has one hidden layer of 32 ReLU
units; losses average over the valid steps of the batch (not sums); advantages are not
normalised; the actor and critic have separate Adam optimisers; no bootstrap at truncation
(the paper's Monte-Carlo return), `bootstrap_truncation=True` adds gamma * V(s_T) there.

`mode="nstep"` is A2C as Stable-Baselines3 runs it (`NStepA2C`): rollouts of `num_steps` steps
of `num_envs` auto-resetting envs, bootstrapped GAE(gamma, gae_lambda) advantages (lambda 1:
n-step returns), and one step of one optimiser over actor and critic (`actor_lr`; RMSprop as
torch's with `optimizer="rmsprop"`, SB3's default) on

    -mean[log pi(a|s) * A] + value_coef * mean[(R - V(s))^2] - entropy_coef * mean[entropy]

with the gradient's global norm clipped at `max_grad_norm`. It shares PPO's rollout, GAE,
observation and reward normalisation and gSDE (`evoac.algorithms.ppo`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from evoac import exploration, networks
from evoac.algorithms.actor_critic import ActorCriticLearner
from evoac.algorithms.algorithm import (
    EXPLORE_FINAL_OBS,
    LOSSES,
    TRAIN_EPISODES,
    TRAIN_RETURN_MAX,
    TRAIN_RETURN_MEAN,
    TRAIN_STEPS,
    episode_step_range,
)
from evoac.algorithms.ppo import PPO, PPOConfig, RunLengthSchedules
from evoac.config import FieldError, option
from evoac.distributions import ActionSettings
from evoac.envs import Trajectory, rollout
from evoac.exploration import ObsNormSettings, RewardNormSettings
from evoac.networks import InitSettings

OPTIMIZERS = ("adam", "rmsprop")


@dataclass(frozen=True)
class A2CConfig(
    ActionSettings, ObsNormSettings, RewardNormSettings, InitSettings, RunLengthSchedules
):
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
    mode: str = option(
        "episodic",
        "episodic: the paper's, whole episodes and Monte-Carlo returns; nstep: SB3's, rollouts "
        "of num_envs x num_steps, GAE, one optimiser over actor and critic at actor_lr",
        choices=("episodic", "nstep"),
    )
    num_envs: int = option(1, "nstep: environments stepped side by side (SB3's n_envs)", low=1)
    num_steps: int = option(5, "nstep: steps of each environment per update (SB3's n_steps)", low=1)
    gae_lambda: float = option(
        1.0, "nstep: GAE lambda (1: n-step returns, SB3's)", low=0.0, high=1.0, batchable=True
    )
    optimizer: str = option(
        "adam", "adam, or rmsprop as torch's (eps outside the root; SB3's A2C)", choices=OPTIMIZERS
    )
    rmsprop_alpha: float = option(
        0.99, "optimizer=rmsprop: decay of the mean squared gradient (torch's alpha)", low=0.0,
        high=1.0,
    )  # fmt: skip
    rmsprop_eps: float = option(
        1e-5, "optimizer=rmsprop: added to the root mean square (SB3's rms_prop_eps)", low=0.0
    )
    anneal_lr: bool = option(False, "nstep: anneal actor_lr linearly to 0 (SB3's lin_X)")
    anneal_iterations: int = option(
        0, "anneal_lr: updates over which the rate falls to 0; 0: the run's budget", low=0
    )

    @property
    def num_envs_field(self) -> str:
        """The field `--num-envs` sets: episodes side by side, or nstep's envs."""
        return "num_envs" if self.mode == "nstep" else "episodes_per_update"

    def as_ppo(self) -> PPOConfig:
        """The PPO config that runs this n-step A2C: one epoch of one minibatch, no clipping
        (PPO's surrogate has A2C's gradient at ratio 1), the rollout settings carried over."""
        shared = {f: getattr(self, f) for f in _SHARED_WITH_PPO}
        return PPOConfig(
            **shared,
            learning_rate=self.actor_lr,
            num_minibatches=1,
            update_epochs=1,
            norm_adv=self.normalize_advantages,
            clip_vloss=False,
            ent_coef=self.entropy_coef,
            vf_coef=self.value_coef,
        )


NSTEP_ONLY = ("num_envs", "num_steps", "gae_lambda", "anneal_lr", "norm_reward", "reward_clip")
"""A2C fields that only `mode="nstep"` reads (refused off their defaults in episodic mode)."""
EPISODIC_ONLY = ("critic_lr", "episodes_per_update", "bootstrap_truncation")
"""Fields that only the episodic mode reads (nstep: one optimiser, rollouts, bootstraps)."""
_SHARED_WITH_PPO = (
    "actor_hidden", "critic_hidden", "activation", "num_envs", "num_steps", "gamma",
    "gae_lambda", "max_grad_norm", "anneal_lr", "anneal_iterations", "norm_reward",
    "reward_clip", "ortho_init", "obs_norm", "obs_norm_clip", "log_std_init", "action_squash",
    "use_sde", "sde_sample_freq",
)  # fmt: skip


def check_mode(config: A2CConfig) -> None:
    """One-line `FieldError`s for a setting the config's mode (or optimiser) would ignore."""
    defaults = A2CConfig()
    unread = NSTEP_ONLY + ("use_sde",) if config.mode == "episodic" else EPISODIC_ONLY
    for name in unread:
        if getattr(config, name) != getattr(defaults, name):
            other = "nstep" if config.mode == "episodic" else "episodic"
            raise FieldError(
                type(config), name, getattr(config, name),
                f"applies only to {{mode}}={other}; this config's is {config.mode} (leave "
                f"{{{name}}} at its default {getattr(defaults, name)!r})",
            )  # fmt: skip
    if config.optimizer != "rmsprop":
        for name in ("rmsprop_alpha", "rmsprop_eps"):
            if getattr(config, name) != getattr(defaults, name):
                raise FieldError(
                    type(config), name, getattr(config, name),
                    "applies only to {optimizer}=rmsprop; this config's is "
                    f"{config.optimizer}",
                )  # fmt: skip


def rmsprop(rate: Any, config: A2CConfig) -> optax.GradientTransformation:
    """torch's RMSprop as SB3's A2C builds it: `g / (sqrt(v) + eps)`, `v` from 0."""
    return optax.rmsprop(
        rate, decay=config.rmsprop_alpha, eps=config.rmsprop_eps, eps_in_sqrt=False
    )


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


class A2C(ActorCriticLearner):
    """A2C learner (an `algorithm.Learner`): static settings here, all changing data in
    `A2CState`; `step` is one update. `A2C(config, ...)` with `mode="nstep"` builds an
    `NStepA2C`, so that `a2c` and the hybrids over it take either mode."""

    name: ClassVar[str] = "a2c"
    config_cls: ClassVar[type] = A2CConfig

    def __new__(cls, config: A2CConfig, *args: Any) -> Any:
        check_mode(config)
        if config.mode == "nstep":
            return NStepA2C(config, *args)
        return super().__new__(cls)

    def __getnewargs__(self) -> tuple:
        return (self.config,)  # what `__new__` dispatches on, for copy and pickle

    def __init__(self, config: A2CConfig, env: Any, env_params: Any, horizon: int):
        super().__init__(config, env, env_params, horizon)
        self.actor_opt = self._optimizer(config.actor_lr)
        self.critic_opt = self._optimizer(config.critic_lr)
        self.episodes_per_update = config.episodes_per_update
        self.episodes_per_iteration = config.episodes_per_update
        self.parallel_episodes = config.episodes_per_update  # side by side in a rollout
        self.episode_sources = ("a2c_episode",)
        self.step_range = episode_step_range(config.episodes_per_update, horizon)
        self.steps_per_iteration = 0  # the episodes' lengths

    def _optimizer(self, lr: float) -> optax.GradientTransformation:
        base = rmsprop(lr, self.config) if self.config.optimizer == "rmsprop" else optax.adam(lr)
        return self.clipped(base)

    def init_from_actor(self, actor_params: Any, key: jax.Array) -> A2CState:
        """A fresh critic and optimisers around given actor parameters (used by the hybrids)."""
        critic_params = networks.init_params(self.critic, key, self.obs_dim)
        return A2CState(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt_state=self.actor_opt.init(actor_params),
            critic_opt_state=self.critic_opt.init(critic_params),
        )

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

    def step(self, state: A2CState, key: jax.Array) -> tuple[A2CState, dict]:
        batch = self.sample_episodes(state.actor_params, key, self.config.episodes_per_update)
        stats = exploration.get_obs_stats(state.actor_params)
        state, metrics = self.update(state, batch)
        state = self.fold_obs(state, stats, batch.obs, batch.valid)
        returns = batch.episode_return
        metrics |= {
            TRAIN_RETURN_MEAN: returns.mean(),
            TRAIN_RETURN_MAX: returns.max(),
            TRAIN_EPISODES: jnp.int32(returns.shape[0]),
            TRAIN_STEPS: batch.length.sum(),
            EXPLORE_FINAL_OBS: exploration.final_observations(batch.next_obs, batch.valid),
        }
        return state, metrics


class NStepA2C(PPO):
    """SB3's A2C (`mode="nstep"`, see the module docstring): PPO's rollout learner with one
    epoch of one minibatch, A2C's loss and SB3's optimisers. `config` is the `PPOConfig` it
    runs (`A2CConfig.as_ppo`), `a2c_config` the one it was given."""

    name: ClassVar[str] = "a2c"
    config_cls: ClassVar[type] = A2CConfig

    def __init__(self, config: A2CConfig, env: Any, env_params: Any, horizon: int):
        self.a2c_config = config
        super().__init__(config.as_ppo(), env, env_params, horizon)
        self.episode_sources = ("a2c_episode",)

    def _base_optimizer(self, rate: Any) -> optax.GradientTransformation:
        if self.a2c_config.optimizer == "rmsprop":
            return rmsprop(rate, self.a2c_config)
        return optax.adam(rate)

    def loss(
        self, params: dict, minibatch: dict, clip_coef: jax.Array | float | None = None
    ) -> tuple[jax.Array, dict]:
        """SB3's A2C loss on the rollout (`clip_coef` unused) and its parts."""
        cfg = self.config
        log_probs, entropy = self.actor_scores(
            params["actor"], minibatch["obs"], minibatch["actions"]
        )
        advantages = minibatch["advantages"]
        if cfg.norm_adv:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        policy_loss = -(advantages * log_probs).mean()
        values = self.critic_batch(params["critic"], minibatch["obs"])[..., 0]
        value_loss = ((minibatch["returns"] - values) ** 2).mean()  # SB3's mse, no 1/2
        entropy = entropy.mean()
        parts = {"policy": policy_loss, "value": value_loss, "entropy": entropy}
        return policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_loss, parts
