"""ES strategies: exact updates by hand, selection, noise, shaping, and jittability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac.algorithms.strategies import (
    BestES,
    WeightedES,
    centered_rank_shaping,
    gaussian_noise,
    make_strategy,
    raw_shaping,
    zscore_shaping,
)
from evoac.errors import EvoacError

MEAN = np.array([0.1, -0.2, 0.3], np.float32)
EPS = np.array([[1.0, 0.5, -1.0], [-0.5, 2.0, 0.0], [0.3, -0.7, 1.2], [-1.5, 0.1, 0.4]], np.float32)
FITNESS = np.array([1.0, 4.0, 2.0, 9.0], np.float32)


@pytest.mark.parametrize("step_normalization", ["population", "unit"])
def test_weighted_tell_equals_hand_computation(step_normalization):
    std, lr = 0.5, 0.1
    es = WeightedES(4, std, lr, "zscore", step_normalization=step_normalization)
    state = es.init(jax.random.PRNGKey(0), jnp.asarray(MEAN))
    population = MEAN + std * EPS
    new = es.tell(jax.random.PRNGKey(1), state, jnp.asarray(population), jnp.asarray(FITNESS))

    f = FITNESS.astype(np.float64)
    weights = (f - f.mean()) / f.std()  # z-scored returns, population std
    direction = sum(w * e for w, e in zip(weights, EPS.astype(np.float64), strict=True))
    if step_normalization == "population":
        expected = MEAN + lr / (4 * std) * direction
    else:
        expected = MEAN + lr * direction / np.linalg.norm(direction)
    np.testing.assert_allclose(np.asarray(es.mean(new)), expected, rtol=1e-5, atol=1e-6)
    # the step points to the fitter candidates
    best = population[np.argmax(FITNESS)]
    assert np.linalg.norm(np.asarray(new.mean) - best) < np.linalg.norm(MEAN - best)


def test_best_tell_takes_argmax_candidate():
    es = BestES(4, 0.5)
    state = es.init(jax.random.PRNGKey(0), jnp.asarray(MEAN))
    population = jnp.asarray(MEAN + 0.5 * EPS)
    new = es.tell(jax.random.PRNGKey(1), state, population, jnp.asarray(FITNESS))
    np.testing.assert_array_equal(np.asarray(new.mean), np.asarray(population[3]))
    # without keep_parent a worse generation still replaces the parent
    worse = es.tell(jax.random.PRNGKey(2), new, population, jnp.array([5.0, 1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(worse.mean), np.asarray(population[0]))


def test_best_keep_parent_keeps_parent_unless_a_child_beats_it():
    es = BestES(4, 0.5, keep_parent=True)
    state = es.init(jax.random.PRNGKey(0), jnp.asarray(MEAN))
    population = jnp.asarray(MEAN + 0.5 * EPS)
    # the first generation always replaces the initial parent (fitness -inf)
    state = es.tell(jax.random.PRNGKey(1), state, population, jnp.asarray(FITNESS))
    parent = np.asarray(state.mean)
    np.testing.assert_array_equal(parent, np.asarray(population[3]))
    assert float(state.parent_fitness) == 9.0

    children = population + 1.0
    kept = es.tell(jax.random.PRNGKey(2), state, children, jnp.array([8.0, 9.0, 3.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(kept.mean), parent)  # a tie does not replace
    assert float(kept.parent_fitness) == 9.0

    beaten = es.tell(jax.random.PRNGKey(3), kept, children, jnp.array([8.0, 9.0, 9.5, 0.0]))
    np.testing.assert_array_equal(np.asarray(beaten.mean), np.asarray(children[2]))
    assert float(beaten.parent_fitness) == 9.5


@pytest.mark.parametrize("population_size", [6, 5])
def test_antithetic_noise_comes_in_mirrored_pairs(population_size):
    eps = np.asarray(gaussian_noise(jax.random.PRNGKey(0), population_size, 3, antithetic=True))
    half = (population_size + 1) // 2
    assert eps.shape == (population_size, 3)
    np.testing.assert_array_equal(eps[half:], -eps[: population_size - half])
    plain = np.asarray(gaussian_noise(jax.random.PRNGKey(0), population_size, 3, False))
    assert not np.allclose(plain[half:], -plain[: population_size - half])

    es = WeightedES(population_size, 0.1, 0.01, antithetic=True)
    state = es.init(jax.random.PRNGKey(0), jnp.asarray(MEAN))
    offsets = np.asarray(es.ask(jax.random.PRNGKey(1), state)) - MEAN
    np.testing.assert_allclose(offsets[half:], -offsets[: population_size - half], atol=1e-6)


def test_noise_is_standard_normal_and_the_same_however_it_is_traced():
    """One noise per key, eager, jitted or vmapped, whatever JAX's default bit layout is set to
    around it (the draw fixes its own), and standard normal draws."""
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    eager = np.stack([np.asarray(gaussian_noise(k, 50, 226, False)) for k in keys])
    batched = jax.jit(jax.vmap(lambda k: gaussian_noise(k, 50, 226, False)))(keys)
    np.testing.assert_array_equal(np.asarray(batched), eager)
    for partitionable in (True, False):
        with jax.threefry_partitionable(partitionable):
            again = np.asarray(jax.jit(lambda k: gaussian_noise(k, 50, 226, False))(keys[0]))
        np.testing.assert_array_equal(again, eager[0])
    draws = eager.ravel()  # 45,200 draws
    assert abs(draws.mean()) < 0.02 and abs(draws.std() - 1.0) < 0.02
    assert abs(np.mean(draws**3)) < 0.05 and abs(np.mean(draws**4) - 3.0) < 0.1
    # Each hash gives two draws, which land half an array apart: neither they nor
    # neighbours may be related.
    flat = eager.reshape(len(keys), -1)
    half = flat.shape[1] // 2
    assert abs(np.corrcoef(flat[:, :half].ravel(), flat[:, half:].ravel())[0, 1]) < 0.02
    assert abs(np.corrcoef(draws[0::2], draws[1::2])[0, 1]) < 0.02
    assert not np.allclose(eager[0], eager[1])


def test_antithetic_pairs_with_equal_fitness_cancel():
    es = WeightedES(4, 0.1, 0.01, antithetic=True)
    state = es.init(jax.random.PRNGKey(0), jnp.asarray(MEAN))
    population = es.ask(jax.random.PRNGKey(1), state)
    new = es.tell(jax.random.PRNGKey(2), state, population, jnp.array([1.0, 3.0, 1.0, 3.0]))
    np.testing.assert_allclose(np.asarray(new.mean), MEAN, atol=1e-6)


def test_fitness_shapings():
    fitness = jnp.array([3.0, -1.0, 10.0, 0.5, 2.0])
    z = np.asarray(zscore_shaping(fitness))
    assert z.mean() == pytest.approx(0.0, abs=1e-6)
    assert z.std() == pytest.approx(1.0, rel=1e-5)
    ranks = np.asarray(centered_rank_shaping(fitness))
    np.testing.assert_allclose(ranks, [0.25, -0.5, 0.5, -0.25, 0.0])
    # ranks ignore the scale of the returns
    np.testing.assert_allclose(np.asarray(centered_rank_shaping(fitness**3)), ranks)
    np.testing.assert_array_equal(np.asarray(raw_shaping(fitness)), np.asarray(fitness))
    # a constant generation carries no signal rather than dividing by zero
    np.testing.assert_array_equal(np.asarray(zscore_shaping(jnp.ones(4))), 0.0)


def test_make_strategy_picks_variant_and_rejects_unknown():
    kwargs = dict(population_size=4, std=0.1, learning_rate=0.01, num_dims=3)
    assert isinstance(make_strategy("paper", selection="weighted", **kwargs), WeightedES)
    best = make_strategy("paper", selection="best", keep_parent=True, **kwargs)
    assert isinstance(best, BestES) and best.keep_parent
    with pytest.raises(EvoacError, match="nope"):
        make_strategy("nope", selection="weighted", **kwargs)


TARGET = jnp.array([1.0, -2.0, 0.5, 3.0])


def sphere(population):
    return -((population - TARGET) ** 2).sum(-1)


def run_loop(es, key, generations):
    state = es.init(key, jnp.zeros(4))
    ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    for g in range(generations):
        ask_key, tell_key = jax.random.split(jax.random.fold_in(key, g))
        population = ask(ask_key, state)
        state = tell(tell_key, state, population, sphere(population))
    return state


def run_scan(es, key, generations):
    def body(state, g):
        ask_key, tell_key = jax.random.split(jax.random.fold_in(key, g))
        population = es.ask(ask_key, state)
        return es.tell(tell_key, state, population, sphere(population)), None

    return jax.jit(
        lambda: jax.lax.scan(body, es.init(key, jnp.zeros(4)), jnp.arange(generations))
    )()[0]


@pytest.mark.parametrize(
    "es",
    [
        WeightedES(16, 0.1, 0.05),
        WeightedES(16, 0.1, 0.05, "centered_rank", antithetic=True, step_normalization="unit"),
        BestES(16, 0.1),
        BestES(16, 0.1, antithetic=True, keep_parent=True),
    ],
    ids=["weighted", "weighted-rank-antithetic-unit", "best", "best-keep-parent"],
)
def test_strategy_same_in_python_loop_and_lax_scan(es):
    key = jax.random.PRNGKey(7)
    looped = run_loop(es, key, 30)
    scanned = run_scan(es, key, 30)
    np.testing.assert_allclose(np.asarray(looped.mean), np.asarray(scanned.mean), rtol=1e-5)
    # and it maximises: the mean moved towards the optimum
    start = float(sphere(jnp.zeros((1, 4)))[0])
    assert float(sphere(looped.mean[None])[0]) > start + 1.0


def test_candidates_taking_turns_on_lanes_score_as_one_lane_each():
    import dataclasses

    from evoac.algorithms.registry import build_config, get_entry
    from evoac.envs import make_env

    env, env_params, spec = make_env("CartPole-v0")
    config = build_config("es", "paper")
    queued = get_entry("es").build(config, env, env_params, spec.horizon)
    side_by_side = get_entry("es").build(
        dataclasses.replace(config, candidate_lanes=0), env, env_params, spec.horizon
    )
    assert queued.lanes == 4 and side_by_side.lanes == config.population_size
    seeds = 3
    states = jax.vmap(queued.init)(jax.random.split(jax.random.PRNGKey(0), seeds))
    # wide noise: candidates from falling at once to balancing for the whole horizon
    population = jax.vmap(
        lambda s, k: s.strategy.mean + 3.0 * jax.random.normal(k, (50, queued.num_dims))
    )(states, jax.random.split(jax.random.PRNGKey(1), seeds))
    keys = jax.random.split(jax.random.PRNGKey(2), seeds)
    a = jax.jit(jax.vmap(queued.evaluate_candidates))(population, keys)
    b = jax.jit(jax.vmap(side_by_side.evaluate_candidates))(population, keys)
    np.testing.assert_array_equal(np.asarray(a.lengths), np.asarray(b.lengths))
    np.testing.assert_array_equal(np.asarray(a.returns), np.asarray(b.returns))
    lengths = np.asarray(a.lengths)
    assert lengths.min() < 20 and lengths.max() == spec.horizon
