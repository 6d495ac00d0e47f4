"""ES strategies, the paper's and evosax's, behind one ask / tell interface that maximises."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from evosax.core.optimizer import clipup as evosax_clipup

from evoac.algorithms.registry import build_config
from evoac.algorithms.strategies import (
    EVOSAX_STRATEGIES,
    EvosaxES,
    clipup,
    make_strategy,
    strategy_names,
)
from evoac.cli import main
from evoac.errors import EvoacError

NUM_DIMS = 6
TARGET = jnp.linspace(-1.0, 1.0, NUM_DIMS)
# The paper strategy is listed once by name; both of its variants are tested.
VARIANTS = [("paper", "weighted"), ("paper", "best")] + [
    (name, "weighted") for name in strategy_names() if name != "paper"
]


def build(name: str, selection: str = "weighted", population_size: int = 16, **kwargs):
    return make_strategy(
        name,
        selection=selection,
        population_size=population_size,
        std=0.1,
        learning_rate=0.05,
        num_dims=NUM_DIMS,
        **kwargs,
    )


def fitness_of(population: jax.Array) -> jax.Array:
    """Higher is better: minus the squared distance to TARGET."""
    return -jnp.sum((population - TARGET) ** 2, axis=-1)


REQUIRED = ("paper", "augmented_rs", "open_es", "cma_es", "snes", "pgpe")
OWN = ("paper", "augmented_rs")
"""evoac's own strategies; the others are evosax's, behind `EvosaxES`."""


def run_strategy(name: str, strategy, key: jax.Array) -> dict:
    """Everything the per-strategy test checks, in one jitted program (one compile each).

    25 generations inside `lax.scan` from the origin, recording the first one; for the
    required strategies also the first generation told the negated fitness.
    """

    def generation(state, k):
        ask_key, tell_key = jax.random.split(k)
        population = strategy.ask(ask_key, state)
        fitness = fitness_of(population)
        state = strategy.tell(tell_key, state, population, fitness)
        return state, (population, fitness, state)

    @jax.jit
    def run(k):
        init_key, scan_key = jax.random.split(k)
        state = strategy.init(init_key, jnp.zeros(NUM_DIMS))
        keys = jax.random.split(scan_key, 25)
        final, (populations, fitnesses, states) = jax.lax.scan(generation, state, keys)
        first = jax.tree.map(lambda x: x[0], states)
        out = {
            "final_mean": strategy.mean(final),
            "first_mean": strategy.mean(first),
            "population": populations[0],
            "fitness": fitnesses[0],
        }
        if name in REQUIRED:
            tell_key = jax.random.split(keys[0])[1]
            wrong = strategy.tell(tell_key, state, populations[0], -fitnesses[0])
            out["wrong_mean"] = strategy.mean(wrong)
        if isinstance(strategy, EvosaxES):
            out["best_solution"] = first.best_solution
            out["best_fitness"] = first.best_fitness
            # `EvosaxES.tell` replays `ask`'s state update with another key: must be harmless.
            out["after_ask"] = [
                strategy._es.ask(jax.random.PRNGKey(i), state, strategy.params)[1] for i in (1, 2)
            ]
        return out

    return jax.tree.map(np.asarray, run(key))


@pytest.mark.parametrize(("name", "selection"), VARIANTS, ids=[f"{n}-{s}" for n, s in VARIANTS])
def test_strategy_runs_inside_scan_and_maximises(name, selection, key):
    out = run_strategy(name, build(name, selection), key)
    start = fitness_of(jnp.zeros(NUM_DIMS))
    assert out["final_mean"].shape == (NUM_DIMS,)
    assert np.all(np.isfinite(out["final_mean"]))
    assert float(fitness_of(out["final_mean"])) > float(start)
    if name in REQUIRED:
        # A better candidate wins: the true fitness moves the mean up, its negation down.
        assert float(fitness_of(out["first_mean"])) > float(start)
        assert float(fitness_of(out["wrong_mean"])) < float(start)
    if name not in OWN:
        # evosax minimises; the adapter negates, so evosax's best-so-far is our highest fitness.
        best = int(np.argmax(out["fitness"]))
        np.testing.assert_array_equal(out["best_solution"], out["population"][best])
        assert float(out["best_fitness"]) == pytest.approx(-float(out["fitness"][best]))
        one, two = out["after_ask"]
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(two), strict=True):
            np.testing.assert_array_equal(a, b)


def test_with_mean_recentres_an_evosax_strategy(key):
    strategy = build("snes")
    state = strategy.with_mean(strategy.init(key, jnp.zeros(NUM_DIMS)), TARGET)
    np.testing.assert_array_equal(np.asarray(strategy.mean(state)), np.asarray(TARGET))
    population = jax.jit(strategy.ask)(key, state)
    assert float(jnp.abs(population.mean(0) - TARGET).max()) < 0.1


def equations(jaxpr):
    """Every equation of `jaxpr`, those of its sub-jaxprs (loops, calls) included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, list | tuple) else [value]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from equations(inner)


@pytest.mark.parametrize("method", ["ask", "tell"])
def test_evosax_lapack_calls_stay_unbatched_under_vmap(method, key):
    """Two batched eighs at once wedged XLA's CPU thread pool (vanilla-ea2c with cma_es hung);
    under vmap the adapter loops over the batch, so each eigh sees one matrix."""
    strategy = build("cma_es")
    keys = jax.random.split(key, 3)
    states = jax.vmap(lambda k: strategy.init(k, jnp.zeros(NUM_DIMS)))(keys)
    if method == "ask":
        jaxpr = jax.make_jaxpr(jax.vmap(strategy.ask))(keys, states)
    else:
        population = jnp.zeros((3, 16, NUM_DIMS))
        jaxpr = jax.make_jaxpr(jax.vmap(strategy.tell))(keys, states, population, jnp.ones((3, 16)))
    eighs = [eqn for eqn in equations(jaxpr.jaxpr) if eqn.primitive.name == "eigh"]
    assert eighs
    assert all(eqn.invars[0].aval.shape == (NUM_DIMS, NUM_DIMS) for eqn in eighs)


def test_strategy_std_and_lr_override_the_tuned_defaults(key):
    spec = EVOSAX_STRATEGIES["snes"]
    default = build("snes")
    assert (default.std, default.learning_rate) == (spec.std, spec.learning_rate)
    custom = build("snes", strategy_std=0.5, strategy_lr=0.2)
    assert (custom.std, custom.learning_rate) == (0.5, 0.2)
    np.testing.assert_allclose(np.asarray(custom.init(key, jnp.zeros(NUM_DIMS)).std), 0.5)


def test_unknown_strategy_is_one_error_listing_the_valid_names():
    with pytest.raises(EvoacError, match="unknown strategy 'nope'.*open_es.*cma_es"):
        build("nope")
    with pytest.raises(EvoacError, match="strategy='nope'.*expected one of paper, augmented_rs"):
        build_config("ea2c", overrides={"strategy": "nope"})


def test_odd_population_for_an_antithetic_strategy_is_a_clear_error():
    with pytest.raises(EvoacError, match="open_es cannot use population_size=7"):
        build("open_es", population_size=7)


def test_evosax_adapter_is_a_static_hashable_setting():
    assert build("pgpe") == build("pgpe")
    assert hash(build("pgpe")) == hash(build("pgpe"))
    assert isinstance(build("pgpe"), EvosaxES)


def test_cli_strategy_flag_needs_an_algorithm_with_a_strategy(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "a2c", "--strategy", "cma_es", "--quiet"])
    assert exit_info.value.code == 2
    assert "a2c has no ES strategy; --strategy applies to es" in capsys.readouterr().err


def test_clipup_takes_evosax_steps_without_its_deprecated_global_norm():
    params = jnp.linspace(-1.0, 1.0, 5)
    theirs, ours = evosax_clipup(learning_rate=0.03, max_velocity=0.06), clipup(0.03, 0.06)
    state_theirs, state_ours = theirs.init(params), ours.init(params)
    for step in range(4):  # a growing gradient: the velocity gets clipped from some step on
        grad = jnp.sin(params * (step + 1)) * 10.0**step
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # evosax's own call
            update_theirs, state_theirs = theirs.update(grad, state_theirs)
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            update_ours, state_ours = ours.update(grad, state_ours)
        np.testing.assert_array_equal(update_ours, update_theirs)


def test_augmented_rs_steps_as_sb3_contribs_ars():
    from evoac.algorithms.strategies import AugmentedRandomSearch

    ars = AugmentedRandomSearch(population_size=8, std=0.1, learning_rate=0.02, top=2)
    state = ars.init(jax.random.PRNGKey(0), jnp.arange(5, dtype=jnp.float32))
    population = ars.ask(jax.random.PRNGKey(1), state)
    fitness = jnp.asarray([3.0, -1.0, 7.0, 0.5, 2.0, 4.0, -2.0, 1.0])
    mean = np.asarray(state.mean)
    deltas = (np.asarray(population[:4]) - mean) / 0.1  # sb3-contrib's `deltas`
    np.testing.assert_allclose(np.asarray(population[4:]), mean - 0.1 * deltas, atol=1e-6)
    plus, minus = np.asarray(fitness[:4]), np.asarray(fitness[4:])
    top = np.argsort(-np.maximum(plus, minus))[:2]  # directions 2 (7) and 1 (4)
    sd = np.concatenate([plus[top], minus[top]]).std(ddof=1)  # torch's std: n - 1
    want = mean + 0.02 / (2 * sd + 1e-6) * ((plus - minus)[top] @ deltas[top])
    got = ars.tell(jax.random.PRNGKey(2), state, population, fitness).mean
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    with pytest.raises(EvoacError, match="even population_size"):
        AugmentedRandomSearch(population_size=7, std=0.1, learning_rate=0.02)
