"""The contracts every part of evoac agrees on, and the names of the metrics they report.

An `Algorithm` is what the runner trains: static settings in the object, everything that changes
in an immutable state pytree, and a pure `step` that runs unchanged for one seed or a vmapped
batch of them. A `Learner` is a gradient algorithm a hybrid can drive (A2C, PPO); a `Strategy`
is an ask / tell evolution strategy over flat parameter vectors, fitness maximised. A hybrid
composes one strategy and one learner (`evoac.algorithms.hybrids`), so every learner that satisfies
`Learner` makes its hybrids a registration (`evoac.algorithms.registry`).

The runner reads only the metric keys below (`TRAIN_EPISODES`, ...); anything else an
algorithm reports (`losses/...`, `es/...`) is for people. These are structural protocols:
nothing needs to inherit from them, and `isinstance` checks that the members exist.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax

from evoac.exploration import EXPLORE_NOVELTY_MEAN  # noqa: F401 - a metric name of the contract,

# defined where novelty is computed (exploration sits below the algorithms)

TRAIN_EPISODES = "train/episodes"
"""Training episodes the iteration ran (int): every episode whose experience or return decided
an update, finished or cut by the horizon; the truth of what an iteration spends."""
TRAIN_STEPS = "train/steps"
"""Environment steps of those episodes (int)."""
TRAIN_RETURN_MEAN = "train/return_mean"
"""Mean undiscounted return of those episodes."""
TRAIN_RETURN_MAX = "train/return_max"
"""Best return of those episodes: the runner's first hit comes from it."""
EXPLORE_FINAL_OBS = "explore/final_obs"
"""A learner's behaviour descriptors for a hybrid's novelty `[n, obs_dim]`: the final
observation of each of its episodes (A2C), or of each environment's last finished episode, where
its running one had got to if none finished (PPO's fixed-length rollouts)."""
LOSSES = "losses/"
"""Prefix of a learner's loss metrics (`losses/policy`, ...), which hybrids pass on averaged."""


def source_return_max(source: str) -> str:
    """`train/return_max/SOURCE`: the best return of one kind of training episode.

    An algorithm with more than one `episode_sources` reports one per source (their maximum is
    `TRAIN_RETURN_MAX`), so that a first hit is traced to the kind of episode that made it.
    """
    return f"{TRAIN_RETURN_MAX}/{source}"


@runtime_checkable
class Algorithm(Protocol):
    """What the runner trains: `build(config, env, env_params, horizon)` in the registry.

    `step(state, key) -> (state, metrics)` is one iteration (one A2C update, one ES
    generation, one hybrid round); it must be pure (no Python side effects), so that the runner
    can jit, vmap over seeds and scan it. `metrics` holds scalars (per seed) with at least
    `TRAIN_EPISODES`, `TRAIN_STEPS`, `TRAIN_RETURN_MEAN`, `TRAIN_RETURN_MAX`, and
    `source_return_max(s)` for each of `episode_sources` when there are several.

    What an iteration spends is what `TRAIN_EPISODES` and `TRAIN_STEPS` say: steps vary with
    the episodes' lengths, and nothing here promises that episodes do not. `step_range` bounds
    them and the runner plans step budgets (`RunConfig.max_steps`) with it; an algorithm whose
    iterations spend a constant number (PPO: `num_envs x num_steps`, however many episodes end
    in them) says so in `steps_per_iteration`.
    """

    config: Any
    """The frozen config dataclass the algorithm was built from (saved in config.json)."""
    actor: Any
    """The policy network (`networks.MLP`); `policy_params(state)` are its variables."""
    distribution: Any
    """The action distribution of the actor's outputs (`evoac.distributions`)."""
    episodes_per_iteration: int
    """Training episodes of one iteration where that is a constant; the runner sizes budgets
    and evaluation blocks with it. `TRAIN_EPISODES` remains the count it records."""
    parallel_episodes: int
    """Episodes one seed runs side by side in its widest rollout (bounds the runner's seed
    groups); 0 where its episodes take turns on a few lanes and set no bound."""
    episode_sources: tuple[str, ...]
    """The kinds of training episode an iteration runs, e.g. `("es_candidate",
    "a2c_episode")`: the names of the `source_return_max` metrics."""
    step_range: tuple[int, int]
    """The fewest and the most env steps one iteration can spend (`episode_step_range` where
    every one of `episodes_per_iteration` episodes takes 1 to `horizon` steps)."""
    steps_per_iteration: int
    """The env steps every iteration spends where that is a constant (then `step_range` is
    that twice), else 0."""

    def init(self, key: jax.Array) -> Any:
        """The initial state of one seed."""
        ...

    def step(self, state: Any, key: jax.Array) -> tuple[Any, dict[str, jax.Array]]:
        """One iteration: the next state and its metrics."""
        ...

    def policy_params(self, state: Any) -> Any:
        """The current policy: variables of `actor` (with its observation statistics)."""
        ...


def episode_step_range(episodes: int, horizon: int) -> tuple[int, int]:
    """`step_range` of an iteration of `episodes` episodes that each take 1 to `horizon` steps."""
    return episodes, episodes * horizon


def missing_members(obj: Any, protocol: type) -> list[str]:
    """The members `protocol` declares (attributes and methods) that `obj` lacks, for an
    error message where `isinstance(obj, protocol)` is False."""
    names = set()
    for cls in protocol.__mro__:
        if cls in (Protocol, object) or not getattr(cls, "_is_protocol", False):
            continue
        names |= set(getattr(cls, "__annotations__", {}))
        names |= {n for n, v in vars(cls).items() if callable(v) and not n.startswith("_")}
    return sorted(n for n in names if not hasattr(obj, n))


@runtime_checkable
class Learner(Algorithm, Protocol):
    """A gradient learner a hybrid can drive (`a2c.A2C`, `ppo.PPO`).

    An `Algorithm` of its own whose `step` is one update from `episodes_per_update` fresh
    episodes of its actor (PPO: one rollout, its expected count of finished episodes); a hybrid
    trains a learner for `n` such episodes by scanning `step` `n / episodes_per_update` times. A
    hybrid moves the actor (`with_actor`: an ES step, a spawned child) and shares observation
    statistics (`with_obs_stats`) but never touches the rest of the state (critic, optimisers).
    `name` namespaces the learner's metrics in a hybrid (`a2c/return_mean`) and names its
    hybrids (`e` + name: `ea2c`).
    """

    name: str
    obs_dim: int
    episodes_per_update: int

    def init_from_actor(self, actor_params: Any, key: jax.Array) -> Any:
        """A fresh learner state (critic, optimisers) around given actor variables."""
        ...

    def actor_params(self, state: Any) -> Any:
        """The actor's variables in `state` (statistics included)."""
        ...

    def with_actor(self, state: Any, actor_params: Any, reset_optimizer: bool = False) -> Any:
        """`state` with its actor replaced; `reset_optimizer` also restarts the actor's
        optimiser state, which otherwise keeps its moments across the jump."""
        ...

    def with_obs_stats(self, state: Any, stats: Any) -> Any:
        """`state` with the observation statistics of all its networks replaced."""
        ...


@runtime_checkable
class Strategy(Protocol):
    """An evolution strategy on flat parameter vectors, fitness maximised (`strategies`).

    Static settings in the object, its state an immutable pytree:

        state = strategy.init(key, mean)
        population = strategy.ask(key, state)                 # [population_size, num_dims]
        state = strategy.tell(key, state, population, fitness) # any points, e.g. trained ones
        strategy.mean(state)                                   # the current solution
        state = strategy.with_mean(state, mean)                # re-centred (vanilla hybrids)
    """

    population_size: int

    def init(self, key: jax.Array, mean: jax.Array) -> Any: ...

    def ask(self, key: jax.Array, state: Any) -> jax.Array: ...

    def tell(
        self, key: jax.Array, state: Any, population: jax.Array, fitness: jax.Array
    ) -> Any: ...

    def mean(self, state: Any) -> jax.Array: ...

    def with_mean(self, state: Any, mean: jax.Array) -> Any: ...
