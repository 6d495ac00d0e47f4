"""The ask / tell evolution strategies on flat parameter vectors (paper section 2.2).

A strategy (`algorithm.Strategy`) holds only static settings; its state is an immutable
pytree. The interface is ask / tell with fitness *maximised*:

    state = strategy.init(key, mean)
    population = strategy.ask(key, state)          # [population_size, num_dims]
    state = strategy.tell(key, state, population, fitness)
    strategy.mean(state)                           # the current policy's parameters
    strategy.with_mean(state, mean)                # re-centre (used by vanilla E-A2C)

The paper's two variants are `WeightedES` and `BestES`, two `tell`s of one Gaussian
perturbation (`GaussianES`); every other strategy is an evosax distribution-based strategy
behind one adapter, `EvosaxES` (see `EVOSAX_STRATEGIES`). `PopulationSettings` are the
options of the population, shared by `es` and the hybrids; `population_strategy` builds their
strategy. The ES algorithm over an actor is `evoac.algorithms.es.ES`.

Reading of "normalize this" (the paper is ambiguous): the paper's settings (population 50,
std 0.1, lr 0.001) are those of the classic NES-on-CartPole recipe, whose update is
`mean += lr / (population * std) * sum_i w_i eps_i` with z-scored returns `w`. That is the
default `step_normalization="population"`; `"unit"` instead moves `lr` along the unit vector
of `sum_i w_i eps_i`.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from evosax.algorithms import distribution_based_algorithms
from evosax.core.optimizer import ScaleByClipUpState
from flax import struct

from evoac.algorithms.algorithm import Strategy
from evoac.config import option
from evoac.errors import EvoacError


def zscore_shaping(fitness: jax.Array) -> jax.Array:
    return (fitness - fitness.mean()) / (fitness.std() + 1e-8)


def centered_rank_shaping(fitness: jax.Array) -> jax.Array:
    ranks = jnp.argsort(jnp.argsort(fitness)).astype(jnp.float32)
    return ranks / jnp.maximum(fitness.shape[0] - 1, 1) - 0.5


def raw_shaping(fitness: jax.Array) -> jax.Array:
    return fitness


FITNESS_SHAPINGS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "zscore": zscore_shaping,
    "centered_rank": centered_rank_shaping,
    "raw": raw_shaping,
}


class PaperESState(struct.PyTreeNode):
    mean: jax.Array
    parent_fitness: jax.Array  # fitness of the current parent (BestES with keep_parent)


def gaussian_noise(
    key: jax.Array, population_size: int, num_dims: int, antithetic: bool
) -> jax.Array:
    """Standard normal perturbations; antithetic pairs are `eps, -eps`.

    Drawn with JAX's original Threefry bit layout, in which each hash gives two 32-bit
    draws (the partitionable layout, JAX's default, hashes once per draw): the noise of an
    ES generation costs about half as much (benchmarks/LOG.md). The layout is
    set for this draw only, and the seeds' keys do not depend on the sharding, so results
    still do not depend on how the seeds are split over devices.
    """
    rows = population_size if not antithetic else (population_size + 1) // 2
    with jax.threefry_partitionable(False):
        eps = jax.random.normal(key, (rows, num_dims))
    if not antithetic:
        return eps
    return jnp.concatenate([eps, -eps])[:population_size]


@dataclass(frozen=True)
class GaussianES:
    """Candidates `mean + std * eps` around one point, `eps` standard normal (`gaussian_noise`).

    The paper's two strategies share everything but how `tell` moves the point; each
    declares `antithetic` (mirrored pairs) after its own fields, where its positional
    arguments have always had it.
    """

    population_size: int
    std: float

    def init(self, key: jax.Array, mean: jax.Array) -> PaperESState:
        return PaperESState(mean=mean, parent_fitness=jnp.float32(-jnp.inf))

    def ask(self, key: jax.Array, state: PaperESState) -> jax.Array:
        eps = gaussian_noise(key, self.population_size, state.mean.shape[0], self.antithetic)
        return state.mean + self.std * eps

    def mean(self, state: PaperESState) -> jax.Array:
        return state.mean

    def with_mean(self, state: PaperESState, mean: jax.Array) -> PaperESState:
        return state.replace(mean=mean)


@dataclass(frozen=True)
class WeightedES(GaussianES):
    """Reward-weighted combination of the noises (the paper's Fig. 6)."""

    learning_rate: float
    fitness_shaping: str = "zscore"
    antithetic: bool = False
    step_normalization: str = "population"

    def tell(
        self, key: jax.Array, state: PaperESState, population: jax.Array, fitness: jax.Array
    ) -> PaperESState:
        eps = (population - state.mean) / self.std
        weights = FITNESS_SHAPINGS[self.fitness_shaping](fitness)
        direction = weights @ eps
        if self.step_normalization == "unit":
            step = self.learning_rate * direction / (jnp.linalg.norm(direction) + 1e-8)
        else:
            step = self.learning_rate / (self.population_size * self.std) * direction
        return state.replace(mean=state.mean + step, parent_fitness=fitness.mean())


@dataclass(frozen=True)
class BestES(GaussianES):
    """The best candidate of the generation becomes the parent (the paper's Fig. 7).

    With `keep_parent`, the parent survives unless a child beats the fitness it had when it was
    itself selected (one episode, so a lucky parent can linger: that is the trade-off).
    """

    antithetic: bool = False
    keep_parent: bool = False

    def tell(
        self, key: jax.Array, state: PaperESState, population: jax.Array, fitness: jax.Array
    ) -> PaperESState:
        best = jnp.argmax(fitness)
        replace = fitness[best] > state.parent_fitness if self.keep_parent else jnp.bool_(True)
        return state.replace(
            mean=jnp.where(replace, population[best], state.mean),
            parent_fitness=jnp.where(replace, fitness[best], state.parent_fitness),
        )


@dataclass(frozen=True)
class AugmentedRandomSearch(GaussianES):
    """ARS (Mania et al. 2018) as sb3-contrib's `ARS` runs it: `population_size / 2` directions
    `delta`, each evaluated at `mean + std * delta` and `mean - std * delta` (the antithetic
    halves of `gaussian_noise`); the `top` directions by `max(r+, r-)` step the mean by
    `learning_rate / (top * sd + 1e-6) * sum((r+ - r-) * delta)`, `sd` the standard deviation
    (n - 1) of their 2 * top returns. `top` 0 keeps every direction.
    """

    learning_rate: float
    top: int = 0
    antithetic: bool = True

    def __post_init__(self) -> None:
        if self.population_size % 2:
            raise EvoacError(
                f"strategy augmented_rs needs an even population_size (pairs +-delta); got "
                f"{self.population_size}"
            )
        if self.top > self.population_size // 2:
            raise EvoacError(
                f"ars_top={self.top} exceeds the {self.population_size // 2} directions of "
                f"population_size={self.population_size}; use at most that, or 0 for all"
            )

    def tell(
        self, key: jax.Array, state: PaperESState, population: jax.Array, fitness: jax.Array
    ) -> PaperESState:
        directions = self.population_size // 2
        top = self.top or directions
        deltas = (population[:directions] - state.mean) / self.std
        plus, minus = fitness[:directions], fitness[directions:]
        best = jnp.argsort(-jnp.maximum(plus, minus))[:top]
        spread = jnp.concatenate([plus[best], minus[best]]).std(ddof=1)
        step = self.learning_rate / (top * spread + 1e-6) * ((plus - minus)[best] @ deltas[best])
        return state.replace(mean=state.mean + step, parent_fitness=fitness.mean())


def clipup(
    learning_rate: float, max_velocity: float, momentum: float = 0.9, eps: float = 1e-8
) -> optax.GradientTransformation:
    """ClipUp (Toklu et al. 2020) exactly as evosax builds it (normalised gradient, momentum,
    velocity clipped to `max_velocity`), with `optax.tree.norm` where evosax's calls the
    deprecated `optax.global_norm` on every step."""
    max_ratio = max_velocity / learning_rate

    def init(params: Any) -> ScaleByClipUpState:
        zeros = jax.tree.map(jnp.zeros_like, params)
        return ScaleByClipUpState(velocity=zeros, count=jnp.zeros([], dtype=jnp.int32))

    def update(updates: Any, state: ScaleByClipUpState, params: Any = None) -> tuple:
        velocity = jax.tree.map(lambda v, u: momentum * v + u, state.velocity, updates)
        norm = optax.tree.norm(velocity)
        scale = jnp.where(norm > max_ratio, max_ratio / norm, 1.0)
        velocity = jax.tree.map(lambda v: v * scale, velocity)
        return velocity, ScaleByClipUpState(velocity=velocity, count=state.count + 1)

    return optax.chain(
        optax.normalize_by_update_norm(eps=eps),
        optax.GradientTransformation(init, update),
        optax.scale_by_learning_rate(learning_rate),
    )


OPTIMIZERS: dict[str, Callable[[float], optax.GradientTransformation]] = {
    "sgd": optax.sgd,
    "adam": optax.adam,
    # evosax's default ClipUp for PGPE caps the velocity at twice the learning rate.
    "clipup": lambda lr: clipup(learning_rate=lr, max_velocity=2 * lr),
}


@dataclass(frozen=True)
class EvosaxSpec:
    """How evoac builds one evosax strategy, and its defaults.

    `std` replaces evosax's initial std of 1.0, far too wide for a policy network whose
    weights are about 0.3: 0.1, the paper's ES noise, for all. `learning_rate`, when given,
    builds the strategy's optimiser with `OPTIMIZERS[optimizer]` (OpenAI-ES gets Adam, as in
    Salimans et al., where evosax defaults to SGD); None keeps evosax's own optimiser, or the
    strategy has none. open_es, cma_es, snes and pgpe were checked to learn
    CartPole-v0 with these defaults; the others are only checked to run and to maximise.
    """

    evosax_name: str
    description: str
    std: float = 0.1
    learning_rate: float | None = None
    optimizer: str = "sgd"


EVOSAX_STRATEGIES: dict[str, EvosaxSpec] = {
    "open_es": EvosaxSpec("Open_ES", "OpenAI-ES, antithetic, centred ranks", 0.1, 0.03, "adam"),
    "cma_es": EvosaxSpec("CMA_ES", "CMA-ES, full covariance", 0.1),
    "snes": EvosaxSpec("SNES", "separable natural ES, adapts one std per weight", 0.1, 1.0),
    "pgpe": EvosaxSpec("PGPE", "PGPE, antithetic, ClipUp optimiser", 0.1, 0.03, "clipup"),
    "sep_cma_es": EvosaxSpec("Sep_CMA_ES", "separable (diagonal) CMA-ES", 0.1),
    "simple_es": EvosaxSpec("SimpleES", "Rechenberg's simple ES, mean of the top half", 0.1),
    "ars": EvosaxSpec(
        "ARS", "augmented random search, top half of the directions", 0.1, 0.03, "adam"
    ),
    "asebo": EvosaxSpec("ASEBO", "ES with an adaptive gradient subspace", 0.1, 0.03, "adam"),
    "des": EvosaxSpec("DES", "discovered ES (meta-learned recombination)", 0.1),
    "esmc": EvosaxSpec("ESMC", "ES with meta-loss clipping", 0.1, 0.03, "adam"),
    "rm_es": EvosaxSpec("Rm_ES", "rank-m ES (low-rank covariance), for small populations", 0.1),
    "les": EvosaxSpec("LES", "learned ES (meta-learned update, evosax checkpoint)", 0.1),
    "hill_climbing": EvosaxSpec(
        "HillClimbing", "Gaussian hill climbing from the best point so far", 0.1
    ),
    "simulated_annealing": EvosaxSpec(
        "SimulatedAnnealing", "simulated annealing with Metropolis acceptance", 0.1
    ),
    "iamalgam_univariate": EvosaxSpec("iAMaLGaM_Univariate", "iAMaLGaM, diagonal", 0.1),
    "iamalgam_full": EvosaxSpec("iAMaLGaM_Full", "iAMaLGaM, full covariance", 0.1),
}
"""Registered evosax strategies. Left out, because the adapter cannot drive them soundly:
xNES, MA-ES, LM-MA-ES, CR-FM-NES store the samples they drew in `ask` and update from those
instead of from the population they are told (so told-back A2C-trained members would be
ignored, and `ask`'s state could not be replayed, see `EvosaxES.tell`); GuidedES needs
surrogate gradients; PersistentES and NoiseReuseES are for truncated unrolls; RandomSearch needs
a sampling function; the SV variants run several populations; EvoTF-ES and CMA-anchored LES are
learned strategies whose context models are far slower than the rollouts they steer;
GradientlessDescent has no std to set."""


@dataclass(frozen=True)
class EvosaxES:
    """Any registered evosax strategy behind the ask / tell interface, fitness maximised.

    evosax minimises, so `tell` negates the fitness. The evosax object is built once, from
    the static fields, and kept out of equality and hashing; its params are rebuilt on each
    call (cheap, and safe to do inside a trace).

    Under `vmap` (the runner's seeds) `ask` and `tell` loop over the batch instead of batching:
    two batched LAPACK calls at once (CMA-ES's eigendecomposition in `ask` and in `tell`'s
    replay) wedged XLA's CPU thread pool here (jaxlib 0.10.2, every worker waiting in
    `ParallelBatchMap`). On CPU, CMA-ES also runs far faster with `OPENBLAS_NUM_THREADS=1`.
    """

    name: str
    population_size: int
    num_dims: int
    std: float
    learning_rate: float | None = None

    def __post_init__(self):
        spec = EVOSAX_STRATEGIES[self.name]
        cls = distribution_based_algorithms[spec.evosax_name]
        accepts = inspect.signature(cls.__init__).parameters
        kwargs: dict[str, Any] = {}
        if "std_schedule" in accepts:
            kwargs["std_schedule"] = optax.constant_schedule(self.std)
        if self.learning_rate is not None and "optimizer" in accepts:
            kwargs["optimizer"] = OPTIMIZERS[spec.optimizer](self.learning_rate)
        try:
            es = cls(
                population_size=self.population_size, solution=jnp.zeros(self.num_dims), **kwargs
            )
        except AssertionError as err:
            raise EvoacError(
                f"strategy {self.name} cannot use population_size={self.population_size}: "
                f"{err or 'evosax rejected it'}"
            ) from None
        object.__setattr__(self, "_es", es)
        object.__setattr__(self, "_ask_state", jax.custom_batching.sequential_vmap(self._ask))
        object.__setattr__(self, "_tell_state", jax.custom_batching.sequential_vmap(self._tell))

    @property
    def params(self) -> Any:
        params = self._es.default_params
        if hasattr(params, "std_init"):
            params = params.replace(std_init=jnp.asarray(self.std, dtype=jnp.float32))
        return params

    def _ask(self, key: jax.Array, state: Any) -> tuple[jax.Array, Any]:
        return self._es.ask(key, state, self.params)

    def _tell(self, key: jax.Array, state: Any, population: jax.Array, fitness: jax.Array) -> Any:
        # Replay `ask`'s state update (see `tell`), then tell the negated fitness.
        _, state = self._es.ask(key, state, self.params)
        return self._es.tell(key, population, -fitness, state, self.params)[0]

    def init(self, key: jax.Array, mean: jax.Array) -> Any:
        return self._es.init(key, mean, self.params)

    def ask(self, key: jax.Array, state: Any) -> jax.Array:
        population, _ = self._ask_state(key, state)
        return population

    def tell(self, key: jax.Array, state: Any, population: jax.Array, fitness: jax.Array) -> Any:
        """Update from `population` (any points, e.g. A2C-trained members) and their fitness.

        `ask` returns only the population, but some strategies also update their state there
        (CMA-ES caches the eigendecomposition of its covariance). That update does not depend
        on the key for any registered strategy (a test checks it), so it is replayed here.
        """
        return self._tell_state(key, state, population, fitness)

    def mean(self, state: Any) -> jax.Array:
        return state.mean

    def with_mean(self, state: Any, mean: jax.Array) -> Any:
        return state.replace(mean=mean)


def _describe_evosax(spec: EvosaxSpec) -> str:
    lr = f", {spec.optimizer} lr {spec.learning_rate:g}" if spec.learning_rate is not None else ""
    return f"evosax {spec.evosax_name}: {spec.description} [std {spec.std:g}{lr}]"


STRATEGY_DESCRIPTIONS: dict[str, str] = {
    "paper": "the paper's: weighted or best candidate (es: selection, vanilla-ea2c: es_update), "
    "ea2c: best member plus noisy copies",
    "augmented_rs": "ARS as sb3-contrib's: +-delta pairs, the top ars_top by max(r+, r-), step "
    "lr / (top * std of their returns) [noise_std, learning_rate]",
} | {name: _describe_evosax(spec) for name, spec in EVOSAX_STRATEGIES.items()}


def strategy_names() -> list[str]:
    return list(STRATEGY_DESCRIPTIONS)


def make_strategy(
    name: str,
    *,
    selection: str,
    population_size: int,
    std: float,
    num_dims: int,
    learning_rate: float = 0.001,
    fitness_shaping: str = "zscore",
    antithetic: bool = False,
    step_normalization: str = "population",
    keep_parent: bool = False,
    strategy_std: float | None = None,
    strategy_lr: float | None = None,
    top_directions: int = 0,
) -> Strategy:
    """Build the strategy called `name`; `paper` picks weighted or best by `selection`.

    `std` and `learning_rate` are the paper strategy's and `augmented_rs`'s (with
    `top_directions`); an evosax strategy uses `strategy_std` and `strategy_lr`, or its tuned
    defaults from `EVOSAX_STRATEGIES` where those are None.
    """
    if name == "augmented_rs":
        return AugmentedRandomSearch(population_size, std, learning_rate, top_directions)
    if name == "paper":
        if selection == "best":
            return BestES(population_size, std, antithetic, keep_parent)
        return WeightedES(
            population_size, std, learning_rate, fitness_shaping, antithetic, step_normalization
        )
    if name in EVOSAX_STRATEGIES:
        spec = EVOSAX_STRATEGIES[name]
        return EvosaxES(
            name,
            population_size,
            num_dims,
            spec.std if strategy_std is None else strategy_std,
            spec.learning_rate if strategy_lr is None else strategy_lr,
        )
    raise EvoacError(f"unknown strategy {name!r}; valid strategies: {', '.join(strategy_names())}")


@dataclass(frozen=True)
class PopulationSettings:
    """The population of every ES-based algorithm: ES candidates, or a hybrid's learners."""

    strategy: str = option(
        "paper",
        "ES strategy: the paper's or an evosax one (see `evoac list`)",
        choices=tuple(STRATEGY_DESCRIPTIONS),
    )
    population_size: int = option(
        50, "candidates (ES) or learners (E-A2C) per generation (paper: 50)", low=2
    )
    noise_std: float = option(
        0.1,
        "paper strategy: std of the Gaussian noise on the actor's parameters (paper: 0.1)",
        low=0.0,
        low_open=True,
        batchable=True,
    )
    strategy_std: float | None = option(
        None, "evosax strategy: initial std (none: its tuned default)", low=0.0, low_open=True
    )
    strategy_lr: float | None = option(
        None, "evosax strategy: learning rate (none: its tuned default)", low=0.0, low_open=True
    )


def population_strategy(
    settings: PopulationSettings, num_dims: int, *, selection: str, **paper: Any
) -> Strategy:
    """`make_strategy` of the population `settings`; `paper`: the paper strategy's options."""
    return make_strategy(
        settings.strategy,
        selection=selection,
        population_size=settings.population_size,
        std=settings.noise_std,
        num_dims=num_dims,
        strategy_std=settings.strategy_std,
        strategy_lr=settings.strategy_lr,
        **paper,
    )
