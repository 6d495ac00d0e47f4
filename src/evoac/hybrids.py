"""Hybrids of an ES strategy and the A2C learner (paper section 3).

Both are compositions: they hold an `A2C` learner and an ES strategy from `evoac.es` and call
their methods; nothing of either algorithm is re-implemented here.

`VanillaEA2C` (3.1, Fig. 8) alternates, every iteration, one ES generation around the current
actor and one A2C gradient update from the ES result; the next generation spawns from the
A2C-updated actor. `EvolutionaryA2C` (3.2) keeps a population of whole learners (actor, critic,
optimiser state), trains every member with A2C, selects the best as the parent and spawns the
next population from it.

Choices where the paper is vague are documented on each class and exposed as options.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from evoac import exploration, networks
from evoac.a2c import A2C, A2CConfig, A2CState
from evoac.config import option
from evoac.envs import EvoacError, episode_returns
from evoac.es import ES, STRATEGY_DESCRIPTIONS, ESConfig, ESSettings, make_strategy
from evoac.exploration import EpisodeSummary, NoveltySearch, NoveltySettings


def project(config: Any, config_cls: type, **values: Any) -> Any:
    """The `config_cls` config made of the fields of `config` that `config_cls` declares."""
    names = [f.name for f in dataclasses.fields(config_cls) if f.name not in values]
    return config_cls(**{name: getattr(config, name) for name in names}, **values)


def _broadcast(tree: Any, size: int) -> Any:
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (size, *jnp.shape(x))), tree)


# ---- Vanilla E-A2C ---------------------------------------------------------------------------


@dataclass(frozen=True)
class VanillaEA2CConfig(ESSettings, A2CConfig):
    """The A2C settings, the ES settings, and how the two are chained."""

    es_update: str = option(
        "weighted",
        "paper strategy: ES update of each iteration, weighted combination or best candidate",
        choices=("weighted", "best"),
    )
    adam_on_jump: str = option(
        "keep",
        "actor Adam state after the ES moves the actor: keep its moments or reset them",
        choices=("keep", "reset"),
    )


class VanillaEA2CState(struct.PyTreeNode):
    learner: A2CState
    strategy_state: Any
    archive: Any = None  # novelty archive of the ES part (novelty_weight > 0)


class VanillaEA2C:
    """One ES generation, then one A2C update from the ES result, every iteration.

    The ES generation is re-centred on the current actor (`with_mean` of the flattened
    parameters), evaluates `population_size` candidates for one episode each, and updates
    (weighted or best, option `es_update`; or any evosax strategy, option `strategy`, which
    keeps its adapted std or covariance across iterations). A2C then makes one gradient update
    from `episodes_per_update` episodes of the ES result. The critic belongs to A2C: the ES never
    perturbs it.

    Adam across the ES jump (option `adam_on_jump`; the paper is silent): `keep` (default)
    treats the jump as an outside edit of the parameters and keeps the moment estimates, which
    describe the gradients near a point the jump moves little (a weighted step is small; a
    best-candidate jump moves each weight by about `noise_std`); `reset` restarts the actor's
    Adam every iteration, which makes every A2C step Adam's first, a sign step of size
    `actor_lr`. The critic's Adam is always kept: the critic does not jump.

    The current policy is the A2C-updated actor, from which the next generation spawns.

    Exploration options: the ES part mixes novelty into its fitness (its archive is in the
    state); with `obs_norm` the statistics live in the learner's networks and take in the
    observations of the ES candidates and of A2C's episodes alike.
    """

    def __init__(self, config: VanillaEA2CConfig, env: Any, env_params: Any, horizon: int):
        self.config = config
        self.a2c = A2C(project(config, A2CConfig), env, env_params, horizon)
        self.es = ES(
            project(config, ESConfig, selection=config.es_update), env, env_params, horizon
        )
        self.strategy = self.es.strategy
        self.actor = self.a2c.actor
        self.episodes_per_iteration = (
            self.es.episodes_per_iteration + self.a2c.episodes_per_iteration
        )
        self.parallel_episodes = max(self.es.parallel_episodes, self.a2c.parallel_episodes)
        self.episode_sources = (*self.es.episode_sources, *self.a2c.episode_sources)

    def init(self, key: jax.Array) -> VanillaEA2CState:
        learner_key, strategy_key = jax.random.split(key)
        learner = self.a2c.init(learner_key)
        flat, _ = ravel_pytree(exploration.trainable(learner.actor_params))
        return VanillaEA2CState(
            learner, self.strategy.init(strategy_key, flat), self.es.novelty.init(self.es.obs_dim)
        )

    def policy_params(self, state: VanillaEA2CState) -> Any:
        return state.learner.actor_params

    def jump(self, learner: A2CState, actor_params: Any) -> A2CState:
        """Move the learner's actor to `actor_params`, handling Adam by `adam_on_jump`."""
        learner = learner.replace(actor_params=actor_params)
        if self.config.adam_on_jump == "reset":
            learner = learner.replace(actor_opt_state=self.a2c.actor_opt.init(actor_params))
        return learner

    def step(self, state: VanillaEA2CState, key: jax.Array) -> tuple[VanillaEA2CState, dict]:
        ask_key, eval_key, tell_key, a2c_key = jax.random.split(key, 4)
        flat, _ = ravel_pytree(exploration.trainable(state.learner.actor_params))
        stats = exploration.get_obs_stats(state.learner.actor_params)
        strategy_state = self.strategy.with_mean(state.strategy_state, flat)
        population = self.strategy.ask(ask_key, strategy_state)
        episodes = self.es.evaluate_candidates(population, eval_key, stats)
        es_returns, es_lengths = episodes.returns, episodes.lengths
        fitness, stats, archive, explore_metrics = self.es.explore(stats, state.archive, episodes)
        strategy_state = self.strategy.tell(tell_key, strategy_state, population, fitness)
        mean = self.strategy.mean(strategy_state)
        learner = self.jump(state.learner, self.es.actor_variables(mean, stats))
        learner = self.a2c.with_obs_stats(learner, stats)
        learner, a2c_metrics = self.a2c.step(learner, a2c_key)

        es_episodes, a2c_episodes = es_returns.shape[0], self.a2c.episodes_per_iteration
        metrics = {k: v for k, v in a2c_metrics.items() if k.startswith("losses/")}
        metrics |= {
            "train/return_mean": (
                es_returns.sum() + a2c_metrics["train/return_mean"] * a2c_episodes
            )
            / (es_episodes + a2c_episodes),
            "train/return_max": jnp.maximum(es_returns.max(), a2c_metrics["train/return_max"]),
            "train/episodes": jnp.int32(es_episodes) + a2c_metrics["train/episodes"],
            "train/steps": es_lengths.sum() + a2c_metrics["train/steps"],
            "es/return_mean": es_returns.mean(),
            "es/return_max": es_returns.max(),
            "a2c/return_mean": a2c_metrics["train/return_mean"],
            "train/return_max/es_candidate": es_returns.max(),
            "train/return_max/a2c_episode": a2c_metrics["train/return_max"],
            **explore_metrics,
        }
        return VanillaEA2CState(learner, strategy_state, archive), metrics


# ---- Evolutionary A2C ------------------------------------------------------------------------


@dataclass(frozen=True)
class EA2CConfig(NoveltySettings, A2CConfig):
    """The A2C settings of every member, and the population around them."""

    strategy: str = option(
        "paper",
        "ES strategy: paper (best member + noisy copies) or an evosax one (see `evoac list`)",
        choices=tuple(STRATEGY_DESCRIPTIONS),
    )
    population_size: int = option(50, "learners per generation (paper: 50)", low=2)
    noise_std: float = option(
        0.1,
        "paper strategy: std of the noise on the parent's actor (paper: 0.1)",
        low=0.0,
        low_open=True,
    )
    a2c_episodes: int = option(
        5, "A2C training episodes of every member per generation (paper: 5)", low=1
    )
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
    strategy_std: float | None = option(
        None, "evosax strategy: initial std (none: its tuned default)", low=0.0, low_open=True
    )
    strategy_lr: float | None = option(
        None, "evosax strategy: learning rate (none: its tuned default)", low=0.0, low_open=True
    )


class EA2CState(struct.PyTreeNode):
    spawn_key: jax.Array  # with `parent` and `strategy_state`: the next population (`population`)
    parent: A2CState  # the last selected member: the current policy and its critic
    parent_fitness: jax.Array
    strategy_state: Any
    archive: Any = None  # novelty archive (novelty_weight > 0)


class EvolutionaryA2C:
    """A population of A2C learners; the best becomes the parent of the next population.

    Every generation, A2C trains every member (vmapped) for `a2c_episodes` episodes, i.e.
    `a2c_episodes / episodes_per_update` updates (scanned). A member's fitness
    (`selection_metric`, the paper says only "based on the rewards obtained") is the mean return
    of its training episodes (`mean`, default), of its last update's episodes (`last`), or of
    `selection_episodes` extra episodes after training (`extra`; they decide the update, so they
    are charged as training episodes). The fittest trained member becomes the parent. With
    `selection_common`, every member's extra episodes share their keys, so members are compared
    on the same start states (common random numbers), not on their luck in drawing them.

    Spawning: with the `paper` strategy (an `evoac.es.BestES`), the next population is the
    parent (if `elitism`) plus copies whose actor parameters get Gaussian noise of std
    `noise_std`. With an evosax strategy, the trained members' actors are told back with their
    fitness (the CEM-RL pattern) and the next actors are asked from the strategy (again with the
    parent as the elite). Either way, the noise touches only the actor: every member starts
    from a copy of the parent's critic and of both its Adam states (the copies are near the
    parent, so its moment estimates still fit; the paper does not say). Strategies whose mean
    update recombines the told points (CMA-ES, Sep-CMA-ES, SimpleES) take in what A2C learned;
    gradient estimators with zero-sum utilities (OpenAI-ES, SNES, PGPE, ARS) cancel the drift
    all members share, so their mean follows A2C only through the elite (on CartPole-v0, 4
    seeds, 5000 episodes: cma_es, snes, open_es hit 200 in 4 of 4 seeds, pgpe in 2 of 4).

    The current policy is the selected parent's actor. Initially the parent is a freshly
    initialised learner and the first population is spawned from it.

    The state keeps the key the next population spawns from, not the population: `step`
    spawns it first (`population(state)`, the same learners either way). Carrying 50 learners
    (parameters and both Adam states) between iterations cost copies, selects and per-leaf
    slices in the runner's loops: about 1 s of ea2c's 5.3 s compile (benchmarks/README.md).

    Exploration options: with novelty, the parent is the member with the best mix of return
    and novelty ranks (the descriptor is the mean final observation of the episodes its
    fitness comes from), and the strategy is told that mix; `parent_fitness` stays the return.
    With `obs_norm`, every member's A2C updates its own copy of the statistics, and the
    children inherit the parent's.
    """

    def __init__(self, config: EA2CConfig, env: Any, env_params: Any, horizon: int):
        self.config = config
        self.env, self.env_params, self.horizon = env, env_params, horizon
        self.a2c = A2C(project(config, A2CConfig), env, env_params, horizon)
        self.actor = self.a2c.actor
        if config.a2c_episodes % config.episodes_per_update:
            raise EvoacError(
                f"a2c_episodes={config.a2c_episodes} is not a multiple of "
                f"episodes_per_update={config.episodes_per_update}"
            )
        self.updates_per_member = config.a2c_episodes // config.episodes_per_update
        template = networks.param_template(self.actor, self.a2c.obs_dim)
        flat, self.unravel = ravel_pytree(exploration.trainable(template))
        self.novelty = NoveltySearch.from_settings(config)
        self.strategy = make_strategy(
            config.strategy,
            selection="best",
            population_size=config.population_size,
            std=config.noise_std,
            learning_rate=1.0,  # unused by the best-candidate strategy
            num_dims=flat.shape[0],
            strategy_std=config.strategy_std,
            strategy_lr=config.strategy_lr,
        )
        self.selection_episodes = (
            config.selection_episodes if config.selection_metric == "extra" else 0
        )
        self.episodes_per_iteration = config.population_size * (
            config.a2c_episodes + self.selection_episodes
        )
        # Every member's A2C episodes run side by side.
        self.parallel_episodes = config.population_size * config.episodes_per_update
        self.episode_sources = ("member_training",) + (
            ("selection_episode",) if self.selection_episodes else ()
        )

    def init(self, key: jax.Array) -> EA2CState:
        parent_key, strategy_key, spawn_key = jax.random.split(key, 3)
        parent = self.a2c.init(parent_key)
        flat, _ = ravel_pytree(exploration.trainable(parent.actor_params))
        strategy_state = self.strategy.init(strategy_key, flat)
        return EA2CState(
            spawn_key=spawn_key,
            parent=parent,
            parent_fitness=jnp.float32(-jnp.inf),
            strategy_state=strategy_state,
            archive=self.novelty.init(self.a2c.obs_dim),
        )

    def policy_params(self, state: EA2CState) -> Any:
        return state.parent.actor_params

    def population(self, state: EA2CState) -> A2CState:
        """The learners the next generation trains, leading axis [population]."""
        return self.spawn(state.parent, state.strategy_state, state.spawn_key)

    def spawn(self, parent: A2CState, strategy_state: Any, key: jax.Array) -> A2CState:
        """The next population: actors asked from the strategy, the rest copied from `parent`."""
        size = self.config.population_size
        stats = exploration.get_obs_stats(parent.actor_params)
        actors = jax.vmap(lambda flat: exploration.set_obs_stats(self.unravel(flat), stats))(
            self.strategy.ask(key, strategy_state)
        )
        members = _broadcast(parent, size).replace(actor_params=actors)
        if self.config.elitism:
            members = jax.tree.map(lambda m, p: m.at[0].set(p), members, parent)
        return members

    def train_member(self, member: A2CState, key: jax.Array) -> tuple[A2CState, dict]:
        """A2C updates of one member, scanned; metrics have a leading axis [update]."""
        return jax.lax.scan(self.a2c.step, member, jax.random.split(key, self.updates_per_member))

    def selection_returns(self, actor_params: Any, key: jax.Array) -> EpisodeSummary:
        """One member's `selection_episodes` extra episodes.

        Final observations and observation moments are collected only when novelty or
        `obs_norm` needs them (else None).
        """
        greedy = self.config.selection_greedy

        def policy(obs, k):
            return networks.act(self.actor, actor_params, obs, k, greedy=greedy)

        args = (self.env, self.env_params, policy, key, self.horizon, self.selection_episodes)
        if self.novelty.enabled or self.config.obs_norm:
            return exploration.episode_summaries(*args)
        return EpisodeSummary(*episode_returns(*args), None, None)

    def _fold_obs_stats(self, member: A2CState, moments: exploration.Moments) -> A2CState:
        stats = exploration.get_obs_stats(member.actor_params)
        stats = exploration.update_obs_stats(stats, exploration.reduce_moments(moments))
        return self.a2c.with_obs_stats(member, stats)

    def fitness(self, train_metrics: dict, selection: jax.Array | None) -> jax.Array:
        """Fitness of every member `[population]` by `selection_metric`."""
        metric = self.config.selection_metric
        if metric == "extra":
            return selection.mean(-1)
        if metric == "last":
            return train_metrics["train/return_mean"][:, -1]
        return train_metrics["train/return_mean"].mean(-1)

    def train_population(
        self, members: A2CState, key: jax.Array
    ) -> tuple[A2CState, jax.Array, jax.Array | None, dict]:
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
        episodes = train_metrics["train/episodes"].sum()
        steps = train_metrics["train/steps"].sum()
        return_sum = (train_metrics["train/return_mean"] * self.config.episodes_per_update).sum()
        return_max = train_metrics["train/return_max"].max()
        source_max = {"train/return_max/member_training": return_max}
        selection, descriptors = None, None
        if self.novelty.enabled:
            final_obs = train_metrics["explore/final_obs"]  # [population, update, episode, dim]
            descriptors = final_obs.reshape(size, -1, final_obs.shape[-1]).mean(1)
        if self.selection_episodes:
            if self.config.selection_common:  # common random numbers: a fairer comparison
                select_keys = jnp.broadcast_to(select_key, (size, *select_key.shape))
            else:
                select_keys = jax.random.split(select_key, size)
            extra = jax.vmap(self.selection_returns)(trained.actor_params, select_keys)
            selection = extra.returns
            episodes += selection.size
            steps += extra.lengths.sum()
            return_sum += selection.sum()
            return_max = jnp.maximum(return_max, selection.max())
            source_max["train/return_max/selection_episode"] = selection.max()
            if self.novelty.enabled:
                descriptors = extra.final_obs.mean(1)
            if self.config.obs_norm:  # experience too: each member's statistics take it in
                trained = jax.vmap(self._fold_obs_stats)(trained, extra.moments)
        fitness = self.fitness(train_metrics, selection)
        metrics = {k: v.mean() for k, v in train_metrics.items() if k.startswith("losses/")}
        metrics |= {
            "train/return_mean": return_sum / episodes,
            "train/return_max": return_max,
            "train/episodes": episodes,
            "train/steps": steps,
            **source_max,
        }
        return trained, fitness, descriptors, metrics

    def next_generation(
        self,
        state: EA2CState,
        trained: A2CState,
        fitness: jax.Array,
        key: jax.Array,
        descriptors: jax.Array | None = None,
    ) -> EA2CState:
        """Select the fittest trained member as the parent, tell the strategy, spawn.

        With novelty (and `descriptors`), selection and strategy use the mixed fitness.
        """
        tell_key, spawn_key = jax.random.split(key)
        score, archive = fitness, state.archive
        if descriptors is not None:
            score, archive, _ = self.novelty.fitness(state.archive, fitness, descriptors)
        best = jnp.argmax(score)
        parent = jax.tree.map(lambda x: x[best], trained)
        flat_actors = jax.vmap(lambda p: ravel_pytree(exploration.trainable(p))[0])(
            trained.actor_params
        )
        strategy_state = self.strategy.tell(tell_key, state.strategy_state, flat_actors, score)
        return EA2CState(
            spawn_key=spawn_key,
            parent=parent,
            parent_fitness=fitness[best],
            strategy_state=strategy_state,
            archive=archive,
        )

    def step(self, state: EA2CState, key: jax.Array) -> tuple[EA2CState, dict]:
        train_key, next_key = jax.random.split(key)
        trained, fitness, descriptors, metrics = self.train_population(
            self.population(state), train_key
        )
        if descriptors is not None:
            novelties = exploration.novelty(state.archive, descriptors, self.novelty.k)
            metrics["explore/novelty_mean"] = novelties.mean()
        state = self.next_generation(state, trained, fitness, next_key, descriptors)
        metrics |= {"ea2c/fitness_best": state.parent_fitness, "ea2c/fitness_mean": fitness.mean()}
        return state, metrics
