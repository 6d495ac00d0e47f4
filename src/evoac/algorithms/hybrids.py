"""Hybrids of an ES strategy and a gradient learner (paper section 3).

Both are compositions of an `algorithm.Strategy` and any `algorithm.Learner`: they
call their methods, re-implement nothing of either and name no learner. The registry builds
them with `Composition(hybrid, learner class)` and a config class that joins the hybrid's
settings (`VanillaSettings`, `EvolutionarySettings`) and the learner's: `vanilla-ea2c` and
`ea2c` are the two over A2C, `vanilla-eppo` and `eppo` the two over PPO.

`VanillaHybrid` (3.1, Fig. 8) alternates, every iteration, one ES generation around the current
actor and one learner update from the ES result; the next generation spawns from the updated
actor. `EvolutionaryHybrid` (3.2) keeps a population of whole learners (actor, critic,
optimiser state), trains every member, selects the best as the parent and spawns the next
population from it.

Choices where the paper is vague are documented on each class and exposed as options.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from evoac import exploration, networks
from evoac.algorithms.algorithm import (
    EXPLORE_FINAL_OBS,
    EXPLORE_NOVELTY_MEAN,
    LOSSES,
    TRAIN_EPISODES,
    TRAIN_RETURN_MAX,
    TRAIN_RETURN_MEAN,
    TRAIN_STEPS,
    Learner,
    Strategy,
    source_return_max,
)
from evoac.algorithms.es import ES, ESConfig, ESSettings, selection_option
from evoac.algorithms.strategies import PopulationSettings, population_strategy
from evoac.config import FieldError, option
from evoac.envs import episode_returns
from evoac.exploration import EpisodeSummary, NoveltySearch, NoveltySettings


def project(config: Any, config_cls: type, **values: Any) -> Any:
    """The `config_cls` config made of the fields of `config` that `config_cls` declares."""
    names = [f.name for f in dataclasses.fields(config_cls) if f.name not in values]
    return config_cls(**{name: getattr(config, name) for name in names}, **values)


def pooled_return_mean(means: jax.Array, counts: jax.Array) -> jax.Array:
    """The mean return of the episodes of several updates `[..., update]`: their
    `train/return_mean`s weighted by their `train/episodes`. Where none finished (PPO's
    fixed-length rollouts can end none), the last update's own `train/return_mean`, which
    such a learner fills with its most recently finished returns."""
    total = counts.sum(-1)
    pooled = (means * counts).sum(-1) / jnp.maximum(total, 1)
    return jnp.where(total > 0, pooled, means[..., -1])


def _broadcast(tree: Any, size: int) -> Any:
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (size, *jnp.shape(x))), tree)


def _source_maxima(algo: Any, metrics: dict) -> dict:
    """`train/return_max/SOURCE` of each of `algo`'s episode sources, from its `metrics`."""
    if len(algo.episode_sources) == 1:
        return {source_return_max(algo.episode_sources[0]): metrics[TRAIN_RETURN_MAX]}
    return {source_return_max(s): metrics[source_return_max(s)] for s in algo.episode_sources}


@dataclass(frozen=True)
class Composition:
    """`build(config, env, env_params, horizon)` of `hybrid` over a `learner` learner.

    The learner's config (`learner.config_cls`) is projected from the hybrid's, which holds
    the fields of both.
    """

    hybrid: type
    learner: type

    def __call__(self, config: Any, env: Any, env_params: Any, horizon: int) -> Any:
        learner = self.learner(project(config, self.learner.config_cls), env, env_params, horizon)
        return self.hybrid(config, env, env_params, horizon, learner=learner)


class Hybrid:
    """What both hybrids hold: their config, the env, and the `learner`, whose actor and action
    distribution are the policy's; `build` sets up the rest (and the `strategy`, None: the
    one the config names)."""

    def __init__(
        self,
        config: Any,
        env: Any,
        env_params: Any,
        horizon: int,
        *,
        learner: Learner,
        strategy: Strategy | None = None,
    ):
        self.config = config
        self.env, self.env_params, self.horizon = env, env_params, horizon
        self.learner = learner
        self.actor, self.distribution = learner.actor, learner.distribution
        self.build(strategy)

    def build(self, strategy: Strategy | None) -> None:
        raise NotImplementedError


# ---- Vanilla hybrids ---------------------------------------------------------------------------


@dataclass(frozen=True)
class VanillaSettings(ESSettings):
    """The ES settings, and how the ES and the learner are chained."""

    es_update: str = selection_option(
        "paper strategy: ES update of each iteration, weighted combination or best candidate"
    )
    adam_on_jump: str = option(
        "keep",
        "actor Adam state after the ES moves the actor: keep its moments or reset them",
        choices=("keep", "reset"),
    )
    es_fields: ClassVar[dict[str, str]] = {}
    """ES config fields this config names otherwise (ES field -> its own), where the
    learner's settings hold a field of the ES's name (PPO's `learning_rate`)."""


def learners_field(config_cls: type, name: str) -> Any:
    """A copy of the field `name` of a learner's config, for a hybrid's config whose other
    base declares a field of that name too (the learner's default wins)."""
    learned = config_cls.__dataclass_fields__[name]
    return dataclasses.field(default=learned.default, metadata=learned.metadata)


class VanillaHybridState(struct.PyTreeNode):
    learner: Any
    strategy_state: Any
    archive: Any = None  # novelty archive of the ES part (novelty_weight > 0)


class VanillaHybrid(Hybrid):
    """One ES generation, then one learner update from the ES result, every iteration.

    The ES generation is re-centred on the current actor (`with_mean` of the flattened
    parameters), evaluates `population_size` candidates for one episode each, and updates
    (weighted or best, option `es_update`; or any evosax strategy, option `strategy`, which
    keeps its adapted std or covariance across iterations). The learner then makes one update
    (A2C: one gradient step from `episodes_per_update` episodes) of the ES result. The critic
    belongs to the learner: the ES never perturbs it.

    Adam across the ES jump (option `adam_on_jump`; the paper is silent): `keep` (default)
    treats the jump as an outside edit of the parameters and keeps the moment estimates, which
    describe the gradients near a point the jump moves little (a weighted step is small; a
    best-candidate jump moves each weight by about `noise_std`); `reset` restarts the actor's
    optimiser every iteration, which makes every A2C step Adam's first, a sign step of size
    `actor_lr`. The critic's Adam is always kept: the critic does not jump.

    The current policy is the updated actor, from which the next generation spawns.

    Exploration options: the ES part mixes novelty into its fitness (its archive is in the
    state); with `obs_norm` the statistics live in the learner's networks and take in the
    observations of the ES candidates and of the learner's episodes alike.
    """

    config: VanillaSettings

    def build(self, strategy: Strategy | None) -> None:
        config, learner = self.config, self.learner
        renamed = {name: getattr(config, own) for name, own in config.es_fields.items()}
        # The actor starts as the learner's: ES's own initialisation (zero_init, torch_init)
        # has no say.
        es_config = project(
            config, ESConfig, selection=config.es_update, zero_init=False, torch_init=False,
            **renamed,
        )  # fmt: skip
        args = (self.env, self.env_params, self.horizon)
        self.es = ES(es_config, *args, actor=learner.actor, strategy=strategy)
        self.strategy = self.es.strategy
        self.episodes_per_iteration = (
            self.es.episodes_per_iteration + learner.episodes_per_iteration
        )
        self.parallel_episodes = max(self.es.parallel_episodes, learner.parallel_episodes)
        self.episode_sources = (*self.es.episode_sources, *learner.episode_sources)
        es_steps, learner_steps = self.es.step_range, learner.step_range
        self.step_range = (es_steps[0] + learner_steps[0], es_steps[1] + learner_steps[1])
        self.steps_per_iteration = 0  # the candidates' episodes' lengths

    def init(self, key: jax.Array) -> VanillaHybridState:
        learner_key, strategy_key = jax.random.split(key)
        learner = self.learner.init(learner_key)
        flat, _ = ravel_pytree(exploration.trainable(self.learner.actor_params(learner)))
        return VanillaHybridState(
            learner, self.strategy.init(strategy_key, flat), self.es.novelty.init(self.es.obs_dim)
        )

    def policy_params(self, state: VanillaHybridState) -> Any:
        return self.learner.policy_params(state.learner)

    def jump(self, learner: Any, actor_params: Any) -> Any:
        """Move the learner's actor to `actor_params`, handling Adam by `adam_on_jump`."""
        reset = self.config.adam_on_jump == "reset"
        return self.learner.with_actor(learner, actor_params, reset_optimizer=reset)

    def step(self, state: VanillaHybridState, key: jax.Array) -> tuple[VanillaHybridState, dict]:
        ask_key, eval_key, tell_key, learner_key = jax.random.split(key, 4)
        actor_params = self.learner.actor_params(state.learner)
        flat, _ = ravel_pytree(exploration.trainable(actor_params))
        stats = exploration.get_obs_stats(actor_params)
        strategy_state = self.strategy.with_mean(state.strategy_state, flat)
        population = self.strategy.ask(ask_key, strategy_state)
        episodes = self.es.evaluate_candidates(population, eval_key, stats)
        es_returns, es_lengths = episodes.returns, episodes.lengths
        fitness, stats, archive, explore_metrics = self.es.explore(stats, state.archive, episodes)
        strategy_state = self.strategy.tell(tell_key, strategy_state, population, fitness)
        mean = self.strategy.mean(strategy_state)
        learner = self.jump(state.learner, self.es.actor_variables(mean, stats))
        learner = self.learner.with_obs_stats(learner, stats)
        learner, learned = self.learner.step(learner, learner_key)

        es_episodes, learner_episodes = es_returns.shape[0], learned[TRAIN_EPISODES]
        metrics = {k: v for k, v in learned.items() if k.startswith(LOSSES)}
        metrics |= {
            TRAIN_RETURN_MEAN: (es_returns.sum() + learned[TRAIN_RETURN_MEAN] * learner_episodes)
            / (es_episodes + learner_episodes),
            TRAIN_RETURN_MAX: jnp.maximum(es_returns.max(), learned[TRAIN_RETURN_MAX]),
            TRAIN_EPISODES: jnp.int32(es_episodes) + learned[TRAIN_EPISODES],
            TRAIN_STEPS: es_lengths.sum() + learned[TRAIN_STEPS],
            "es/return_mean": es_returns.mean(),
            "es/return_max": es_returns.max(),
            f"{self.learner.name}/return_mean": learned[TRAIN_RETURN_MEAN],
            **_source_maxima(self.es, {TRAIN_RETURN_MAX: es_returns.max()}),
            **_source_maxima(self.learner, learned),
            **explore_metrics,
        }
        return VanillaHybridState(learner, strategy_state, archive), metrics


# ---- Evolutionary hybrids --------------------------------------------------------------------


@dataclass(frozen=True)
class EvolutionarySettings(PopulationSettings, NoveltySettings):
    """The population of learners around the learner's settings, and how members are chosen.

    A config class of a learner joins these and the learner's settings and declares the field
    `member_episodes_field` names: every member's training episodes per generation (or,
    overriding `member_updates`, its learner updates: PPO's rollouts).
    """

    member_episodes_field: ClassVar[str]
    elitism: bool = option(True, "the parent joins the next population unchanged")
    selection_metric: str = option(
        "mean",
        "member fitness: mean of its training episodes, its last update's, or extra episodes",
        choices=("mean", "last", "extra"),
    )
    selection_episodes: int = option(
        1, "selection_metric=extra: episodes per member (charged as training)", low=1
    )
    selection_greedy: bool = option(True, "selection_metric=extra: act greedily (argmax)")
    selection_common: bool = option(
        False, "selection_metric=extra: every member gets the same episode keys (start states)"
    )

    @property
    def member_episodes(self) -> int:
        return getattr(self, self.member_episodes_field)

    def member_updates(self, episodes_per_update: int) -> int:
        """Learner updates of every member per generation: its episodes in whole updates."""
        if self.member_episodes % episodes_per_update:
            raise FieldError(
                type(self), self.member_episodes_field, self.member_episodes,
                f"is not a multiple of the learner's {episodes_per_update} episodes per update",
            )  # fmt: skip
        return self.member_episodes // episodes_per_update


class EvolutionaryHybridState(struct.PyTreeNode):
    spawn_key: jax.Array  # with `parent` and `strategy_state`: the next population (`population`)
    parent: Any  # the last selected member (a learner state): the current policy and its critic
    parent_fitness: jax.Array
    strategy_state: Any
    archive: Any = None  # novelty archive (novelty_weight > 0)


class EvolutionaryHybrid(Hybrid):
    """A population of learners; the best becomes the parent of the next population.

    Every generation, the learner trains every member (vmapped) for `member_updates` updates
    (scanned): E-A2C's `a2c_episodes / episodes_per_update`, E-PPO's `ppo_updates` rollouts.
    Members copy the parent's whole learner state, so PPO's running environments go on from
    the parent's. A member's fitness (`selection_metric`, the paper says only "based on the
    rewards obtained") is the mean return of its training episodes (`mean`, default), of its
    last update's episodes (`last`), or of `selection_episodes` extra episodes after training
    (`extra`; they decide the update, so they are charged as training episodes). The fittest
    trained member becomes the parent. With `selection_common`, every member's extra episodes
    share their keys, so members are compared on the same start states (common random
    numbers), not on their luck in drawing them.

    Spawning: with the `paper` strategy (a `strategies.BestES`), the next population is
    the parent (if `elitism`) plus copies whose actor parameters get Gaussian noise of std
    `noise_std`. With an evosax strategy, the trained members' actors are told back with their
    fitness (the CEM-RL pattern) and the next actors are asked from the strategy (again with the
    parent as the elite). Either way, the noise touches only the actor (`Learner.with_actor`):
    every member starts from a copy of the parent's critic and optimiser states (the copies are
    near the parent, so its moment estimates still fit; the paper does not say). Strategies
    whose mean update recombines the told points (CMA-ES, Sep-CMA-ES, SimpleES) take in what
    A2C learned; gradient estimators with zero-sum utilities (OpenAI-ES, SNES, PGPE, ARS)
    cancel the drift all members share, so their mean follows A2C only through the elite (on
    CartPole-v0, 4 seeds, 5000 episodes: cma_es, snes, open_es hit 200 in 4 of 4 seeds, pgpe
    in 2 of 4).

    The current policy is the selected parent's actor. Initially the parent is a freshly
    initialised learner and the first population is spawned from it.

    The state keeps the key the next population spawns from, not the population: `step`
    spawns it first (`population(state)`, the same learners either way). Carrying 50 learners
    (parameters and both Adam states) between iterations cost copies, selects and per-leaf
    slices in the runner's loops, a fifth of ea2c's compile (benchmarks/LOG.md).

    Exploration options: with novelty, the parent is the member with the best mix of return
    and novelty ranks (the descriptor is the mean final observation of the episodes its
    fitness comes from), and the strategy is told that mix; `parent_fitness` stays the return.
    With `obs_norm`, every member's learner updates its own copy of the statistics, and the
    children inherit the parent's.
    """

    config: EvolutionarySettings

    def build(self, strategy: Strategy | None) -> None:
        config, learner = self.config, self.learner
        self.name = f"e{learner.name}"  # the namespace of its metrics: ea2c/fitness_best
        self.updates_per_member = config.member_updates(learner.episodes_per_update)
        template = networks.param_template(self.actor, learner.obs_dim)
        flat, self.unravel = ravel_pytree(exploration.trainable(template))
        self.novelty = NoveltySearch.from_settings(config)
        if strategy is None:
            strategy = population_strategy(config, flat.shape[0], selection="best")
        self.strategy = strategy
        self.selection_episodes = (
            config.selection_episodes if config.selection_metric == "extra" else 0
        )
        size, updates = config.population_size, self.updates_per_member
        self.episodes_per_iteration = size * (
            updates * learner.episodes_per_update + self.selection_episodes
        )
        fewest, most = learner.step_range
        selection_steps = size * self.selection_episodes
        self.step_range = (
            size * updates * fewest + selection_steps,
            size * updates * most + selection_steps * self.horizon,
        )
        constant = not self.selection_episodes and learner.steps_per_iteration
        self.steps_per_iteration = size * updates * learner.steps_per_iteration if constant else 0
        # Every member's training episodes run side by side.
        self.parallel_episodes = config.population_size * learner.parallel_episodes
        self.episode_sources = ("member_training",) + (
            ("selection_episode",) if self.selection_episodes else ()
        )

    def init(self, key: jax.Array) -> EvolutionaryHybridState:
        parent_key, strategy_key, spawn_key = jax.random.split(key, 3)
        parent = self.learner.init(parent_key)
        strategy_state = self.strategy.init(strategy_key, self._flat_actor(parent))
        return EvolutionaryHybridState(
            spawn_key=spawn_key,
            parent=parent,
            parent_fitness=jnp.float32(-jnp.inf),
            strategy_state=strategy_state,
            archive=self.novelty.init(self.learner.obs_dim),
        )

    def policy_params(self, state: EvolutionaryHybridState) -> Any:
        return self.learner.policy_params(state.parent)

    def _flat_actor(self, member: Any) -> jax.Array:
        """The trainable actor parameters of a learner state, flattened: what ES searches."""
        return ravel_pytree(exploration.trainable(self.learner.actor_params(member)))[0]

    def population(self, state: EvolutionaryHybridState) -> Any:
        """The learners the next generation trains, leading axis [population]."""
        return self.spawn(state.parent, state.strategy_state, state.spawn_key)

    def spawn(self, parent: Any, strategy_state: Any, key: jax.Array) -> Any:
        """The next population: actors asked from the strategy, the rest copied from `parent`."""
        size = self.config.population_size
        stats = exploration.get_obs_stats(self.learner.actor_params(parent))
        actors = jax.vmap(lambda flat: exploration.set_obs_stats(self.unravel(flat), stats))(
            self.strategy.ask(key, strategy_state)
        )
        members = jax.vmap(self.learner.with_actor)(_broadcast(parent, size), actors)
        if self.config.elitism:
            members = jax.tree.map(lambda m, p: m.at[0].set(p), members, parent)
        return members

    def train_member(self, member: Any, key: jax.Array) -> tuple[Any, dict]:
        """The learner's updates of one member, scanned; metrics have a leading axis [update]."""
        keys = jax.random.split(key, self.updates_per_member)
        return jax.lax.scan(self.learner.step, member, keys)

    def selection_returns(self, actor_params: Any, key: jax.Array) -> EpisodeSummary:
        """One member's `selection_episodes` extra episodes.

        Final observations and observation moments are collected only when novelty or
        `obs_norm` needs them (else None).
        """
        greedy = self.config.selection_greedy

        def policy(obs, k):
            return self.distribution.act(self.actor, actor_params, obs, k, greedy)

        args = (self.env, self.env_params, policy, key, self.horizon, self.selection_episodes)
        if self.novelty.enabled or self.config.obs_norm:
            return exploration.episode_summaries(*args)
        return EpisodeSummary(*episode_returns(*args), None, None)

    def _fold_obs_stats(self, member: Any, moments: exploration.Moments) -> Any:
        stats = exploration.get_obs_stats(self.learner.actor_params(member))
        stats = exploration.update_obs_stats(stats, exploration.reduce_moments(moments))
        return self.learner.with_obs_stats(member, stats)

    def fitness(self, train_metrics: dict, selection: jax.Array | None) -> jax.Array:
        """Fitness of every member `[population]` by `selection_metric`."""
        metric = self.config.selection_metric
        if metric == "extra":
            return selection.mean(-1)
        if metric == "last":
            return train_metrics[TRAIN_RETURN_MEAN][:, -1]
        return pooled_return_mean(train_metrics[TRAIN_RETURN_MEAN], train_metrics[TRAIN_EPISODES])

    def train_population(
        self, members: Any, key: jax.Array
    ) -> tuple[Any, jax.Array, jax.Array | None, dict]:
        """Train every member (vmapped) and score it.

        Returns `(trained, fitness [population], descriptors, metrics)`; the descriptors
        `[population, obs_dim]` (None without novelty) are the mean final observations of the
        episodes the fitness comes from. The metrics cover every training episode of the
        generation, selection episodes included.
        """
        size = self.config.population_size
        train_key, select_key = jax.random.split(key)
        trained, train_metrics = jax.vmap(self.train_member)(
            members, jax.random.split(train_key, size)
        )
        counts = train_metrics[TRAIN_EPISODES]
        episodes, steps = counts.sum(), train_metrics[TRAIN_STEPS].sum()
        # Members that finished no episode leave no NaN: the learner's fallback (all members
        # inherit the parent's last returns, so which member's is the same).
        return_mean = pooled_return_mean(
            train_metrics[TRAIN_RETURN_MEAN].reshape(-1), counts.reshape(-1)
        )
        return_max = train_metrics[TRAIN_RETURN_MAX].max()
        source_max = {source_return_max("member_training"): return_max}
        selection, descriptors = None, None
        if self.novelty.enabled:
            final_obs = train_metrics[EXPLORE_FINAL_OBS]  # [population, update, episode, dim]
            descriptors = final_obs.reshape(size, -1, final_obs.shape[-1]).mean(1)
        if self.selection_episodes:
            if self.config.selection_common:  # common random numbers: a fairer comparison
                select_keys = jnp.broadcast_to(select_key, (size, *select_key.shape))
            else:
                select_keys = jax.random.split(select_key, size)
            actors = jax.vmap(self.learner.actor_params)(trained)
            extra = jax.vmap(self.selection_returns)(actors, select_keys)
            selection = extra.returns
            return_mean = (return_mean * episodes + selection.sum()) / (episodes + selection.size)
            episodes += selection.size
            steps += extra.lengths.sum()
            return_max = jnp.maximum(return_max, selection.max())
            source_max[source_return_max("selection_episode")] = selection.max()
            if self.novelty.enabled:
                descriptors = extra.final_obs.mean(1)
            if self.config.obs_norm:  # experience too: each member's statistics take it in
                trained = jax.vmap(self._fold_obs_stats)(trained, extra.moments)
        fitness = self.fitness(train_metrics, selection)
        metrics = {k: v.mean() for k, v in train_metrics.items() if k.startswith(LOSSES)}
        metrics |= {
            TRAIN_RETURN_MEAN: return_mean,
            TRAIN_RETURN_MAX: return_max,
            TRAIN_EPISODES: episodes,
            TRAIN_STEPS: steps,
            **source_max,
        }
        return trained, fitness, descriptors, metrics

    def next_generation(
        self,
        state: EvolutionaryHybridState,
        trained: Any,
        fitness: jax.Array,
        key: jax.Array,
        descriptors: jax.Array | None = None,
    ) -> EvolutionaryHybridState:
        """Select the fittest trained member as the parent, tell the strategy, spawn.

        With novelty (and `descriptors`), selection and strategy use the mixed fitness.
        """
        tell_key, spawn_key = jax.random.split(key)
        score, archive = fitness, state.archive
        if descriptors is not None:
            score, archive, _ = self.novelty.fitness(state.archive, fitness, descriptors)
        best = jnp.argmax(score)
        parent = jax.tree.map(lambda x: x[best], trained)
        flat_actors = jax.vmap(self._flat_actor)(trained)
        strategy_state = self.strategy.tell(tell_key, state.strategy_state, flat_actors, score)
        return EvolutionaryHybridState(
            spawn_key=spawn_key,
            parent=parent,
            parent_fitness=fitness[best],
            strategy_state=strategy_state,
            archive=archive,
        )

    def step(
        self, state: EvolutionaryHybridState, key: jax.Array
    ) -> tuple[EvolutionaryHybridState, dict]:
        train_key, next_key = jax.random.split(key)
        trained, fitness, descriptors, metrics = self.train_population(
            self.population(state), train_key
        )
        if descriptors is not None:
            novelties = exploration.novelty(state.archive, descriptors, self.novelty.k)
            metrics[EXPLORE_NOVELTY_MEAN] = novelties.mean()
        state = self.next_generation(state, trained, fitness, next_key, descriptors)
        metrics |= {
            f"{self.name}/fitness_best": state.parent_fitness,
            # Summed in shares: a mean of learners' lowest-float fallbacks (PPO's before any
            # episode ended) would overflow to -inf, which the runner reads as divergence.
            f"{self.name}/fitness_mean": (fitness / fitness.shape[0]).sum(),
        }
        return state, metrics
