"""The ES algorithm on the flattened actor parameters (paper section 2.2).

`ES` evaluates each candidate of an ask / tell strategy (`strategies`) by one episode
of the actor, its fitness the return (mixed with novelty under the exploration options).
`ESSettings` are the settings every ES-based algorithm shares (the hybrids' too), `ESConfig`
adds the paper variant (`selection`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from evoac import distributions, exploration, networks
from evoac.algorithms.algorithm import (
    TRAIN_EPISODES,
    TRAIN_RETURN_MAX,
    TRAIN_RETURN_MEAN,
    TRAIN_STEPS,
    Strategy,
    episode_step_range,
)
from evoac.algorithms.strategies import FITNESS_SHAPINGS, PopulationSettings, population_strategy
from evoac.config import FieldError, option
from evoac.envs import env_dims, episode_returns, queued_episode_returns
from evoac.exploration import EpisodeSummary, ExplorationSettings, NoveltySearch


@dataclass(frozen=True)
class ESSettings(distributions.ActionSettings, PopulationSettings, ExplorationSettings):
    """The ES settings every ES-based algorithm shares; `ESConfig` adds the paper variant.

    The exploration options (observation normalisation, novelty search) are documented in
    `evoac.exploration`.
    """

    actor_hidden: tuple[int, ...] = option((32,), "actor hidden layer sizes", low=1)
    activation: str = option("relu", "hidden activation", choices=("relu", "tanh"))
    learning_rate: float = option(
        0.001, "step size of the weighted update", low=0.0, low_open=True, batchable=True
    )
    fitness_shaping: str = option(
        "zscore", "weights from returns (weighted ES)", choices=tuple(FITNESS_SHAPINGS)
    )
    step_normalization: str = option(
        "population",
        "weighted step: lr/(pop*std)*sum or lr*unit vector",
        choices=("population", "unit"),
    )
    antithetic: bool = option(False, "mirrored noise pairs eps, -eps")
    keep_parent: bool = option(False, "best ES: keep the parent unless a child beats it")
    greedy_actions: bool = option(
        True, "candidates act greedily (argmax; continuous: the mean) in their episode"
    )
    candidate_lanes: int = option(
        4, "lanes per seed the candidates' episodes take turns on (0: one each)", low=0
    )
    ars_top: int = option(
        0, "strategy augmented_rs: directions kept for the step (0: all; sb3's n_top)", low=0
    )


def selection_option(help: str) -> Any:
    """The paper's choice of ES update: `weighted` combination or `best` candidate."""
    return option("weighted", help, choices=("weighted", "best"))


@dataclass(frozen=True)
class ESConfig(ESSettings):
    selection: str = selection_option("paper strategy: weighted combination or best candidate")
    zero_init: bool = option(False, "the actor's parameters start at 0 (ARS's zero_policy)")
    torch_init: bool = option(
        False,
        "the actor starts as torch's nn.Linear draws it, weights and biases U(+-1/sqrt(fan_in)) "
        "(sb3-contrib's ARS without zero_policy); else flax's initialisers",
    )


class ESState(struct.PyTreeNode):
    strategy: Any
    obs_stats: Any = None  # running observation statistics (obs_norm), else None
    archive: Any = None  # novelty archive (novelty_weight > 0), else None


class ES:
    """Evolution strategy on the actor: one episode per candidate, fitness = its return.

    With the exploration options, the fitness mixes return and novelty ranks and the
    candidates' observations update the running statistics the actor normalises with (the
    strategy only ever sees the trainable parameters).

    A generation's episodes take turns on `candidate_lanes` lanes per seed, shared by the
    seeds trained side by side (`envs.queued_episode_returns`): with one lane per candidate, a
    generation lasted its longest episode (benchmarks/LOG.md has the gain); each candidate's
    episode is the same either way.
    """

    def __init__(
        self,
        config: ESConfig,
        env: Any,
        env_params: Any,
        horizon: int,
        *,
        actor: Any = None,
        strategy: Strategy | None = None,
    ):
        """`actor` (default: made from `config`) is the network whose parameters the strategy
        searches (a hybrid passes its learner's); `strategy` defaults to `config`'s."""
        if config.zero_init and config.torch_init:
            raise FieldError(
                type(config), "torch_init", True,
                "and {zero_init}=true both set the actor's start; choose one",
            )  # fmt: skip
        self.config = config
        self.env, self.env_params, self.horizon = env, env_params, horizon
        self.obs_dim, self.num_actions = env_dims(env, env_params)
        self.distribution = distributions.for_env(env, env_params, config)
        if actor is None:
            norm = (config.obs_norm, config.obs_norm_clip)
            actor = networks.make_actor(
                config.actor_hidden,
                self.distribution.out_dim,
                config.activation,
                *norm,
                **self.distribution.actor_options,
                torch_init=config.torch_init,
            )
        self.actor = actor
        self.novelty = NoveltySearch.from_settings(config)
        template = networks.param_template(self.actor, self.obs_dim)
        flat, self.unravel = ravel_pytree(exploration.trainable(template))
        self.num_dims = flat.shape[0]
        if strategy is None:
            strategy = population_strategy(
                config,
                self.num_dims,
                selection=config.selection,
                learning_rate=config.learning_rate,
                fitness_shaping=config.fitness_shaping,
                antithetic=config.antithetic,
                step_normalization=config.step_normalization,
                keep_parent=config.keep_parent,
                top_directions=config.ars_top,
            )
        self.strategy = strategy
        self.episodes_per_iteration = config.population_size
        self.episode_sources = ("es_candidate",)
        self.step_range = episode_step_range(config.population_size, horizon)
        self.steps_per_iteration = 0  # the candidates' episodes' lengths
        # Candidates' episodes run on a few lanes per seed that take turns, except where an
        # exploration option needs their observations: then one lane each, side by side.
        self.lanes = config.population_size
        if config.candidate_lanes and not self.explores:
            self.lanes = min(config.candidate_lanes, config.population_size)
        # Queued episodes never wait for the longest of a batch (a lane takes the next waiting
        # episode when its own ends), so they do not limit the runner's seed groups
        # (`runner.seed_group_size`): every seed of a device shares one queue.
        queued = self.lanes < config.population_size
        self.parallel_episodes = 0 if queued else self.lanes

    @property
    def explores(self) -> bool:
        """Whether candidate episodes must report observations (for normalisation or novelty)."""
        return self.config.obs_norm or self.novelty.enabled

    def init(self, key: jax.Array) -> ESState:
        actor_key, strategy_key = jax.random.split(key)
        variables = networks.init_params(self.actor, actor_key, self.obs_dim)
        flat, _ = ravel_pytree(exploration.trainable(variables))
        if self.config.zero_init:  # ARS's zero_policy
            flat = jnp.zeros_like(flat)
        return ESState(
            strategy=self.strategy.init(strategy_key, flat),
            obs_stats=exploration.get_obs_stats(variables),
            archive=self.novelty.init(self.obs_dim),
        )

    def actor_variables(self, flat: jax.Array, obs_stats: Any) -> Any:
        """The actor's variables: unravelled parameters and the statistics (if any)."""
        return exploration.set_obs_stats(self.unravel(flat), obs_stats)

    def policy_params(self, state: ESState) -> Any:
        return self.actor_variables(self.strategy.mean(state.strategy), state.obs_stats)

    def evaluate_candidates(
        self, population: jax.Array, key: jax.Array, obs_stats: Any = None
    ) -> EpisodeSummary:
        """One episode per candidate, acting on observations normalised by `obs_stats`.

        Returns and lengths are `[population]`; final observations and observation moments
        are only collected when an exploration option needs them (else None). Without them,
        the episodes take turns on `candidate_lanes` lanes (`envs.queued_episode_returns`).
        """
        keys = jax.random.split(key, population.shape[0])
        if self.lanes < population.shape[0]:
            table = jax.vmap(self.actor_variables, in_axes=(0, None))(population, obs_stats)
            returns, lengths = queued_episode_returns(
                self.env,
                self.env_params,
                self.candidate_action,
                table,
                jax.vmap(lambda k: jax.random.split(k, 1)[0])(keys),  # `episode_returns`'s
                self.horizon,
                self.lanes,
            )
            return EpisodeSummary(returns, lengths, None, None)

        def one(flat, k):
            params = self.actor_variables(flat, obs_stats)

            def policy(obs, pk):
                return self.candidate_action(params, obs, pk)

            if self.explores:
                summary = exploration.episode_summaries(
                    self.env, self.env_params, policy, k, self.horizon, 1
                )
                return jax.tree.map(lambda x: x[0], summary)
            returns, lengths = episode_returns(
                self.env, self.env_params, policy, k, self.horizon, 1
            )
            return EpisodeSummary(returns[0], lengths[0], None, None)

        return jax.vmap(one)(population, keys)

    def candidate_action(self, params: Any, obs: jax.Array, key: jax.Array) -> jax.Array:
        """A candidate's action (multiply-adds, no dot: `networks.forward`)."""
        greedy = self.config.greedy_actions
        return self.distribution.act(self.actor, params, obs, key, greedy, networks.forward)

    def explore(
        self, obs_stats: Any, archive: Any, episodes: EpisodeSummary
    ) -> tuple[jax.Array, Any, Any, dict]:
        """`(fitness, obs_stats, archive, metrics)` from the candidates' episodes.

        The fitness is the return, or its mix with novelty; the statistics take in the
        candidates' observations (after the episodes, which acted on the old ones).
        """
        fitness, archive, metrics = self.novelty.fitness(
            archive, episodes.returns, episodes.final_obs
        )
        if self.config.obs_norm:
            moments = exploration.reduce_moments(episodes.moments)
            obs_stats = exploration.update_obs_stats(obs_stats, moments)
        return fitness, obs_stats, archive, metrics

    def step(self, state: ESState, key: jax.Array) -> tuple[ESState, dict]:
        ask_key, eval_key, tell_key = jax.random.split(key, 3)
        population = self.strategy.ask(ask_key, state.strategy)
        episodes = self.evaluate_candidates(population, eval_key, state.obs_stats)
        fitness, obs_stats, archive, explore_metrics = self.explore(
            state.obs_stats, state.archive, episodes
        )
        strategy_state = self.strategy.tell(tell_key, state.strategy, population, fitness)
        metrics = {
            TRAIN_RETURN_MEAN: episodes.returns.mean(),
            TRAIN_RETURN_MAX: episodes.returns.max(),
            TRAIN_EPISODES: jnp.int32(population.shape[0]),
            TRAIN_STEPS: episodes.lengths.sum(),
            **explore_metrics,
        }
        return ESState(strategy_state, obs_stats, archive), metrics
