"""Proximal policy optimisation (Schulman et al. 2017), as CleanRL's `ppo.py` runs it but for
its orthogonal initialisation, which `ortho_init` adds (off by default, so that the `cleanrl`
preset's results stay those reported; the `rlzoo` presets turn it on).

An iteration is one rollout of `num_envs` environments for `num_steps` steps each, then
`update_epochs` passes over the batch in `num_minibatches` shuffled minibatches, each one Adam
step (global gradient-norm clip, optionally a learning rate and a clip range annealed linearly
to 0 over `anneal_iterations`, 0: the run's, as SB3's `lin_X` schedules) on

    policy:  mean[max(-A * ratio, -A * clip(ratio, 1 - clip_coef, 1 + clip_coef))]
    value:   vf_coef * 0.5 * mean[(V(s) - R)^2]      (clipped around the old V: clip_vloss)
    entropy: -ent_coef * mean[entropy]

with GAE(gamma, gae_lambda) advantages `A` (standardised per minibatch: norm_adv) and returns
`R = A + V_old(s)`. The environments auto-reset (gymnax `env.step`) and the carry keeps their
states and last observations, so episodes run on across iterations. `terminated` and
`truncated` stay apart: a termination cuts the value, a truncation bootstraps `V` of the
episode's final observation.

Accounting. `train/steps` is `num_envs * num_steps`, every iteration. `train/episodes` counts
the episodes that finished within the rollout; one still running at its end is counted in the
iteration it finishes in. `train/return_mean` and `train/return_max` are over the episodes
finished this iteration; where none finished they repeat each environment's most recently
finished episode (a first hit is never claimed that an earlier iteration did not report), and
before any episode finished they are `NO_RETURN`, the lowest float32 (finite: the runner reads a
non-finite metric as divergence). `explore/final_obs` (a hybrid's novelty descriptors) holds one
observation per environment: where its last episode finished in the rollout ended, else where
its running episode had got to by the rollout's end. `episodes_per_iteration` is only the
expected count once episodes last the horizon, `max(1, num_envs * num_steps // horizon)`: what
the runner sizes budgets with until it has step budgets.

Actions go through `self.distribution` only (`sample`, `log_prob_and_entropy`,
`log_prob_and_entropy_fn`), so any distribution with that interface works unchanged.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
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
)
from evoac.config import FieldError, option
from evoac.distributions import ActionSettings
from evoac.exploration import ObsNormSettings, RewardNormSettings
from evoac.networks import InitSettings

NO_RETURN = float(jnp.finfo(jnp.float32).min)
"""`train/return_mean` and `train/return_max` before any training episode has finished."""


class RunLengthSchedules:
    """`for_run`: a config whose `anneal_iterations=0` means the run's length, resolved by the
    runner once the run is planned (`runner.Trainer`)."""

    def for_run(self, total_iterations: int) -> Any:
        """This config with `anneal_iterations=0` (the run's) resolved: the learner's updates
        over `total_iterations` of the algorithm (`updates_per_iteration` of them each)."""
        annealed = self.anneal_lr or getattr(self, "anneal_clip", False)
        if self.anneal_iterations or not annealed:
            return self
        updates = max(1, total_iterations * self.updates_per_iteration)
        return dataclasses.replace(self, anneal_iterations=updates)

    @property
    def updates_per_iteration(self) -> int:
        """Learner updates (rollout + epochs) per iteration of the algorithm that runs it."""
        return 1


@dataclass(frozen=True)
class PPOConfig(
    ActionSettings, ObsNormSettings, RewardNormSettings, InitSettings, RunLengthSchedules
):
    actor_hidden: tuple[int, ...] = option((64, 64), "actor hidden layer sizes", low=1)
    critic_hidden: tuple[int, ...] = option((64, 64), "critic hidden layer sizes", low=1)
    activation: str = option("tanh", "hidden activation", choices=("relu", "tanh"))
    num_envs: int = option(4, "environments stepped side by side in a rollout", low=1)
    num_steps: int = option(128, "steps of each environment per rollout", low=1)
    learning_rate: float = option(
        2.5e-4, "Adam learning rate", low=0.0, low_open=True, batchable=True
    )
    anneal_lr: bool = option(
        True, "anneal the learning rate linearly to 0 (SB3's lin_X, CleanRL's anneal_lr)"
    )
    anneal_clip: bool = option(False, "anneal clip_coef linearly to 0 as anneal_lr does (lin_X)")
    anneal_iterations: int = option(
        1000,
        "iterations over which anneal_lr and anneal_clip fall to 0 (then stay); 0: the run's "
        "budget, as SB3's schedules (set when the run is planned)",
        low=0,
    )
    gamma: float = option(0.99, "discount factor", low=0.0, high=1.0, batchable=True)
    gae_lambda: float = option(0.95, "GAE lambda", low=0.0, high=1.0, batchable=True)
    num_minibatches: int = option(4, "minibatches per epoch", low=1)
    update_epochs: int = option(4, "passes over the rollout per iteration", low=1)
    norm_adv: bool = option(True, "standardise advantages within each minibatch")
    clip_coef: float = option(
        0.2, "surrogate clipping coefficient", low=0.0, low_open=True, batchable=True
    )
    clip_vloss: bool = option(True, "clip the value loss around the rollout's values")
    ent_coef: float = option(0.01, "weight of the entropy bonus", low=0.0, batchable=True)
    vf_coef: float = option(0.5, "weight of the value loss", low=0.0, low_open=True, batchable=True)
    max_grad_norm: float = option(0.5, "global gradient-norm clip (0: no clip)", low=0.0)

    @property
    def num_envs_field(self) -> str:
        """The field `--num-envs` sets: the envs each seed steps side by side."""
        return "num_envs"


class PPOState(struct.PyTreeNode):
    actor_params: Any
    critic_params: Any
    opt_state: Any
    """One Adam over `{"actor": ..., "critic": ...}` (the gradient norm is clipped jointly)."""
    env_state: Any  # [num_envs]
    obs: jax.Array  # [num_envs, obs_dim]: the next rollout's first observations
    episode_return: jax.Array  # [num_envs]: return so far of each running episode
    last_return: jax.Array  # [num_envs]: return of each env's last finished episode
    finished_any: jax.Array  # [num_envs] bool: whether `last_return` holds one
    discounted_return: jax.Array  # [num_envs]: norm_reward's running discounted return
    return_stats: Any  # norm_reward: running moments of `discounted_return` (one column)
    iteration: jax.Array  # int32: PPO iterations done (the schedules' clock)


class Rollout(struct.PyTreeNode):
    """`num_steps` steps of `num_envs` environments, leading axes `[step, env]`."""

    obs: jax.Array
    actions: jax.Array
    log_probs: jax.Array
    rewards: jax.Array
    terminated: jax.Array
    truncated: jax.Array  # the time limit cut, and not terminated
    next_obs: jax.Array  # the observation after the step, before any reset
    ended_return: jax.Array  # the episode's return where the step ended one, else 0


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """GAE advantages and returns `(A, A + values)`, arrays `[step, ...]`.

    `next_values[t]` is V of the observation after step `t` (the final one where an episode
    ended): `delta_t = r_t + gamma * (1 - terminated_t) * next_values[t] - values[t]`, and
    `A_t = delta_t + gamma * lambda * A_{t+1}` unless an episode ended at `t` (terminated or
    truncated). A truncation thus bootstraps, a termination does not, and the last step of
    the rollout bootstraps its successor.
    """
    deltas = rewards + gamma * jnp.where(terminated, 0.0, next_values) - values
    carries_on = ~(terminated | truncated)

    def back(following, step):
        delta, on = step
        advantage = delta + gamma * gae_lambda * jnp.where(on, following, 0.0)
        return advantage, advantage

    _, advantages = jax.lax.scan(
        back, jnp.zeros_like(deltas[0]), (deltas, carries_on), reverse=True
    )
    return advantages, advantages + values


def remaining(config: Any, iteration: jax.Array) -> jax.Array:
    """`1 - iteration / anneal_iterations`, floored at 0: the share of a linear schedule left
    (SB3's progress_remaining) at the start of PPO iteration `iteration` (from 0)."""
    return jnp.maximum(0.0, 1.0 - iteration / config.anneal_iterations)


def clipped_surrogate(
    log_probs: jax.Array, old_log_probs: jax.Array, advantages: jax.Array, clip_coef: float
) -> jax.Array:
    """PPO's clipped policy loss (to minimise), averaged over the steps."""
    ratio = jnp.exp(log_probs - old_log_probs)
    clipped = jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef)
    return jnp.maximum(-advantages * ratio, -advantages * clipped).mean()


class PPO(ActorCriticLearner):
    """PPO learner (an `algorithm.Learner`): static settings here, all changing data in
    `PPOState`; `step` is one rollout and its update epochs."""

    name: ClassVar[str] = "ppo"
    config_cls: ClassVar[type] = PPOConfig

    def __init__(self, config: PPOConfig, env: Any, env_params: Any, horizon: int):
        batch = config.num_envs * config.num_steps
        if config.anneal_iterations == 0 and (config.anneal_lr or config.anneal_clip):
            raise FieldError(
                PPOConfig, "anneal_iterations", 0,
                "(the run's length) is resolved when a run is planned (`PPOConfig.for_run`); "
                "give a count of iterations to build PPO outside a run",
            )  # fmt: skip
        if batch % config.num_minibatches:
            raise FieldError(
                PPOConfig, "num_minibatches", config.num_minibatches,
                f"does not divide the rollout's {batch} steps, {{num_envs}} x {{num_steps}}; "
                f"use a divisor of {batch}",
            )  # fmt: skip
        super().__init__(config, env, env_params, horizon)
        self.minibatch_size = batch // config.num_minibatches
        self.optimizer = self._optimizer()
        self.steps_per_iteration = batch
        self.step_range = (batch, batch)
        self.episodes_per_iteration = max(1, batch // horizon)
        self.episodes_per_update = self.episodes_per_iteration
        self.parallel_episodes = config.num_envs
        self.episode_sources = ("ppo_episode",)

    def _optimizer(self) -> optax.GradientTransformation:
        cfg = self.config
        updates_per_iteration = cfg.update_epochs * cfg.num_minibatches

        def rate(count):  # CleanRL's: lr * (1 - iteration / anneal_iterations), per iteration
            return cfg.learning_rate * remaining(cfg, count // updates_per_iteration)

        return self.clipped(self._base_optimizer(rate if cfg.anneal_lr else cfg.learning_rate))

    def _base_optimizer(self, rate: Any) -> optax.GradientTransformation:
        """The optimiser under the gradient clip: Adam with eps 1e-5 (CleanRL's and SB3's)."""
        return optax.adam(rate, eps=1e-5)

    # ---- the Learner members ----------------------------------------------------------------

    def init_from_actor(self, actor_params: Any, key: jax.Array) -> PPOState:
        """A fresh critic, optimiser and set of running environments around an actor."""
        critic_key, env_key = jax.random.split(key)
        critic_params = networks.init_params(self.critic, critic_key, self.obs_dim)
        env_keys = jax.random.split(env_key, self.config.num_envs)
        obs, env_state = jax.vmap(self.env.reset, in_axes=(0, None))(env_keys, self.env_params)
        zeros = jnp.zeros((self.config.num_envs,), jnp.float32)
        return PPOState(
            actor_params=actor_params,
            critic_params=critic_params,
            opt_state=self.optimizer.init(self._trainable(actor_params, critic_params)),
            env_state=env_state,
            obs=obs,
            episode_return=zeros,
            last_return=zeros,
            finished_any=jnp.zeros((self.config.num_envs,), bool),
            discounted_return=zeros,
            return_stats=exploration.obs_stats_init(1),
            iteration=jnp.int32(0),
        )

    def with_actor(
        self, state: PPOState, actor_params: Any, reset_optimizer: bool = False
    ) -> PPOState:
        """`state` with its actor replaced; the actor's Adam moments restarted only with
        `reset_optimizer` (the critic's moments and the step count, hence the learning rate's
        schedule, are kept)."""
        state = state.replace(actor_params=actor_params)
        if not reset_optimizer:
            return state
        fresh = self.optimizer.init(self._trainable(actor_params, state.critic_params))

        def pick(path, new, old):
            return new if jax.tree_util.DictKey("actor") in path else old

        return state.replace(
            opt_state=jax.tree_util.tree_map_with_path(pick, fresh, state.opt_state)
        )

    @staticmethod
    def _trainable(actor_params: Any, critic_params: Any) -> dict:
        return {"actor": actor_params, "critic": critic_params}

    # ---- rollout ----------------------------------------------------------------------------

    def rollout(self, state: PPOState, key: jax.Array) -> tuple[PPOState, Rollout]:
        """`num_steps` steps of every environment from where the last rollout stopped."""
        step_env = jax.vmap(self.env.step, in_axes=(0, 0, 0, None))
        distribution, num_envs = self.distribution, self.config.num_envs
        # gSDE's noise matrices: drawn at the rollout's start, then every `resample_every`.
        held = distribution.draw_noise(jax.random.fold_in(key, 1), num_envs)

        def one_step(carry, step):
            env_state, obs, running, noise = carry
            step_key, t = step
            policy_key, env_key = jax.random.split(step_key)
            outputs = networks.apply(self.actor, state.actor_params, obs)
            if noise is None:
                actions = distribution.sample(policy_key, outputs)
            else:
                if distribution.resample_every:
                    fresh = distribution.draw_noise(policy_key, num_envs)
                    noise = jnp.where(
                        (t > 0) & (t % distribution.resample_every == 0), fresh, noise
                    )
                actions = distribution.sample_with_noise(policy_key, outputs, noise)
            log_probs = self.distribution.log_prob_and_entropy(outputs, actions)[0]
            env_keys = jax.random.split(env_key, self.config.num_envs)
            next_obs, env_state, reward, terminated, truncated, info = step_env(
                env_keys, env_state, actions, self.env_params
            )
            reward = reward.astype(jnp.float32)
            ended = terminated | truncated
            running = running + reward
            row = Rollout(
                obs=obs,
                actions=actions,
                log_probs=log_probs,
                rewards=reward,
                terminated=terminated,
                truncated=truncated & ~terminated,
                next_obs=info["final_observation"],
                ended_return=jnp.where(ended, running, 0.0),
            )
            return (env_state, next_obs, jnp.where(ended, 0.0, running), noise), row

        carry = (state.env_state, state.obs, state.episode_return, held)
        keys = jax.random.split(key, self.config.num_steps)
        steps = (keys, jnp.arange(self.config.num_steps))
        (env_state, obs, running, _), batch = jax.lax.scan(one_step, carry, steps)
        return state.replace(env_state=env_state, obs=obs, episode_return=running), batch

    def episode_metrics(self, state: PPOState, batch: Rollout) -> tuple[PPOState, dict]:
        """The accounting of the module docstring, and each env's last finished return."""
        ended = batch.terminated | batch.truncated
        count = ended.sum()
        returns = batch.ended_return
        step_index = jnp.arange(ended.shape[0])[:, None]
        last_end = jnp.max(jnp.where(ended, step_index, -1), axis=0)  # [env], -1: none
        latest = jnp.take_along_axis(returns, jnp.maximum(last_end, 0)[None], axis=0)[0]
        finished = last_end >= 0
        last_return = jnp.where(finished, latest, state.last_return)
        finished_any = state.finished_any | finished
        state = state.replace(last_return=last_return, finished_any=finished_any)

        def over(mask, values):
            some = mask.any()
            mean = jnp.where(mask, values, 0.0).sum() / jnp.maximum(mask.sum(), 1)
            best = jnp.where(mask, values, -jnp.inf).max()
            return some, mean, best

        some_now, mean_now, max_now = over(ended, returns)
        some_ever, mean_last, max_last = over(finished_any, last_return)
        fallback_mean = jnp.where(some_ever, mean_last, NO_RETURN)
        fallback_max = jnp.where(some_ever, max_last, NO_RETURN)
        descriptor_step = jnp.where(finished, last_end, ended.shape[0] - 1)
        final_obs = jnp.take_along_axis(batch.next_obs, descriptor_step[None, :, None], axis=0)[0]
        metrics = {
            TRAIN_EPISODES: count.astype(jnp.int32),
            TRAIN_STEPS: jnp.int32(self.steps_per_iteration),
            TRAIN_RETURN_MEAN: jnp.where(some_now, mean_now, fallback_mean),
            TRAIN_RETURN_MAX: jnp.where(some_now, max_now, fallback_max),
            EXPLORE_FINAL_OBS: final_obs,
        }
        return state, metrics

    def normalize_rewards(self, state: PPOState, batch: Rollout) -> tuple[PPOState, Rollout]:
        """norm_reward: the batch's rewards over the running std of the discounted return.

        As Gymnasium's `NormalizeReward`, except that the statistics take in a whole rollout
        before it is scaled, and a truncation, not only a termination, starts a new return.
        """

        def accumulate(running, step):
            reward, ended = step
            running = running * self.config.gamma + reward
            return jnp.where(ended, 0.0, running), running

        ended = batch.terminated | batch.truncated
        running, returns = jax.lax.scan(accumulate, state.discounted_return, (batch.rewards, ended))
        moments = exploration.batch_moments(returns[..., None], jnp.ones(returns.shape, bool))
        stats = exploration.update_obs_stats(state.return_stats, moments)
        scaled = batch.rewards * jax.lax.rsqrt(stats["var"][0] + 1e-8)
        if self.config.reward_clip > 0:
            scaled = jnp.clip(scaled, -self.config.reward_clip, self.config.reward_clip)
        state = state.replace(discounted_return=running, return_stats=stats)
        return state, batch.replace(rewards=scaled)

    # ---- update -----------------------------------------------------------------------------

    def loss(
        self, params: dict, minibatch: dict, clip_coef: jax.Array | float | None = None
    ) -> tuple[jax.Array, dict]:
        """PPO's loss on a flat minibatch of steps (the surrogate clipped at `clip_coef`,
        default the config's), and its parts."""
        cfg = self.config
        clip_coef = cfg.clip_coef if clip_coef is None else clip_coef
        log_probs, entropy = self.actor_scores(
            params["actor"], minibatch["obs"], minibatch["actions"]
        )
        advantages = minibatch["advantages"]
        if cfg.norm_adv:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        policy_loss = clipped_surrogate(log_probs, minibatch["log_probs"], advantages, clip_coef)
        values = self.critic_batch(params["critic"], minibatch["obs"])[..., 0]
        returns, old_values = minibatch["returns"], minibatch["values"]
        value_loss = (values - returns) ** 2
        if cfg.clip_vloss:
            clipped = old_values + jnp.clip(values - old_values, -cfg.clip_coef, cfg.clip_coef)
            value_loss = jnp.maximum(value_loss, (clipped - returns) ** 2)
        value_loss = 0.5 * value_loss.mean()
        entropy = entropy.mean()
        log_ratio = log_probs - minibatch["log_probs"]
        parts = {
            "policy": policy_loss,
            "value": value_loss,
            "entropy": entropy,
            "approx_kl": ((jnp.exp(log_ratio) - 1.0) - log_ratio).mean(),
            "clipfrac": (jnp.abs(jnp.exp(log_ratio) - 1.0) > clip_coef).mean(),
        }
        return policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_loss, parts

    def update(self, state: PPOState, batch: Rollout, key: jax.Array) -> tuple[PPOState, dict]:
        """`update_epochs` epochs of shuffled minibatch Adam steps on one rollout."""
        cfg = self.config
        values = self.critic_batch(state.critic_params, batch.obs)[..., 0]
        next_values = self.critic_batch(state.critic_params, batch.next_obs)[..., 0]
        advantages, returns = gae(
            batch.rewards, values, next_values, batch.terminated, batch.truncated,
            cfg.gamma, cfg.gae_lambda,
        )  # fmt: skip
        data = {
            "obs": batch.obs,
            "actions": batch.actions,
            "log_probs": batch.log_probs,
            "advantages": advantages,
            "returns": returns,
            "values": values,
        }
        data = jax.tree.map(lambda x: x.reshape(self.steps_per_iteration, *x.shape[2:]), data)
        grad = jax.grad(self.loss, has_aux=True)
        clip_coef = cfg.clip_coef
        if cfg.anneal_clip:
            clip_coef = cfg.clip_coef * remaining(cfg, state.iteration)

        def minibatch_step(carry, minibatch):
            params, opt_state = carry
            grads, parts = grad(params, minibatch, clip_coef)
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), parts

        def epoch(carry, epoch_key):
            order = jax.random.permutation(epoch_key, self.steps_per_iteration)
            shuffled = jax.tree.map(
                lambda x: x[order].reshape(cfg.num_minibatches, self.minibatch_size, *x.shape[1:]),
                data,
            )
            return jax.lax.scan(minibatch_step, carry, shuffled)

        params = self._trainable(state.actor_params, state.critic_params)
        keys = jax.random.split(key, cfg.update_epochs)
        (params, opt_state), parts = jax.lax.scan(epoch, (params, state.opt_state), keys)
        state = state.replace(
            actor_params=params["actor"],
            critic_params=params["critic"],
            opt_state=opt_state,
            iteration=state.iteration + 1,
        )
        return state, {LOSSES + name: value.mean() for name, value in parts.items()}

    def step(self, state: PPOState, key: jax.Array) -> tuple[PPOState, dict]:
        rollout_key, update_key = jax.random.split(key)
        stats = exploration.get_obs_stats(state.actor_params)
        state, batch = self.rollout(state, rollout_key)
        update_batch = batch
        if self.config.norm_reward:
            state, update_batch = self.normalize_rewards(state, batch)
        state, metrics = self.update(state, update_batch, update_key)
        state = self.fold_obs(state, stats, batch.obs, jnp.ones(batch.obs.shape[:-1], bool))
        state, accounting = self.episode_metrics(state, batch)
        return state, metrics | accounting
