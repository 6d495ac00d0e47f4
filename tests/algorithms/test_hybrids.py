"""The hybrids: vanilla E-A2C and evolutionary A2C (accounting, selection, spawning, learning)."""

import csv
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from evoac.algorithms.a2c import A2C, A2CConfig
from evoac.algorithms.algorithm import Algorithm, Learner
from evoac.algorithms.hybrids import Composition, EvolutionaryHybrid, VanillaHybrid, project
from evoac.algorithms.registry import EA2CConfig, build_config, default_budget, get_entry
from evoac.errors import EvoacError
from evoac.runner import RunConfig, train

VanillaEA2C = Composition(VanillaHybrid, A2C)
EvolutionaryA2C = Composition(EvolutionaryHybrid, A2C)


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def trees_differ(a, b) -> bool:
    return any(
        not np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def member(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def small_run(algo: str, iterations: int, per_iteration: int, **overrides):
    """A run of exactly `iterations` iterations (no early stop), 2 seeds, and its results."""
    config = build_config(algo, overrides=overrides)
    run = RunConfig(
        algo=algo,
        num_seeds=2,
        max_episodes=iterations * per_iteration + per_iteration - 1,
        eval_every=per_iteration,
        eval_episodes=2,
        early_stop=False,
    )
    return config, run


# ---- accounting -------------------------------------------------------------------------------


def test_vanilla_charges_population_plus_a2c_episodes(tmp_path):
    population, a2c_episodes, iterations = 4, 2, 3
    per_iteration = population + a2c_episodes
    config, run = small_run(
        "vanilla-ea2c",
        iterations,
        per_iteration,
        population_size=population,
        episodes_per_update=a2c_episodes,
    )
    summary = train(run, config, out=tmp_path, progress=False)
    assert summary["episodes_per_iteration"] == per_iteration
    for seed in summary["per_seed"]:
        assert seed["iterations"] == iterations
        assert seed["train_episodes"] == iterations * per_iteration
        # CartPole episodes last 8 to 200 steps.
        assert 8 * seed["train_episodes"] <= seed["train_steps"] <= 200 * seed["train_episodes"]
    with open(tmp_path / "curves.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert rows and all(row["generation"] == row["iteration"] for row in rows)
    assert all(int(r["train_episodes"]) == per_iteration * int(r["generation"]) for r in rows)


def test_ea2c_charges_population_times_episodes_plus_selection_episodes():
    population, a2c_episodes, selection_episodes, iterations = 3, 2, 2, 2
    per_iteration = population * (a2c_episodes + selection_episodes)
    config, run = small_run(
        "ea2c",
        iterations,
        per_iteration,
        population_size=population,
        a2c_episodes=a2c_episodes,
        selection_metric="extra",
        selection_episodes=selection_episodes,
    )
    summary = train(run, config, progress=False)
    assert summary["episodes_per_iteration"] == per_iteration
    for seed in summary["per_seed"]:
        assert seed["iterations"] == iterations
        assert seed["train_episodes"] == iterations * per_iteration
        assert 8 * seed["train_episodes"] <= seed["train_steps"] <= 200 * seed["train_episodes"]


def test_ea2c_charges_no_selection_episodes_unless_extra(cartpole):
    env, env_params, spec = cartpole
    for metric, expected in (("mean", 5 * 3), ("last", 5 * 3), ("extra", 5 * (3 + 2))):
        config = EA2CConfig(
            population_size=5, a2c_episodes=3, selection_metric=metric, selection_episodes=2
        )
        assert EvolutionaryA2C(config, env, env_params, spec.horizon).episodes_per_iteration == (
            expected
        )


def test_ea2c_a2c_episodes_must_fill_whole_updates(cartpole):
    env, env_params, spec = cartpole
    config = EA2CConfig(a2c_episodes=5, episodes_per_update=2)
    with pytest.raises(EvoacError, match="a2c_episodes=5 is not a multiple"):
        EvolutionaryA2C(config, env, env_params, spec.horizon)


# ---- evolutionary A2C: selection and spawning ---------------------------------------------------


def make_ea2c(cartpole, **overrides) -> EvolutionaryHybrid:
    env, env_params, spec = cartpole
    config = EA2CConfig(population_size=4, a2c_episodes=1, **overrides)
    return EvolutionaryA2C(config, env, env_params, spec.horizon)


@pytest.fixture(scope="module")
def ea2c_paper(cartpole):
    """The paper strategy with 4 members, its initial state and its jitted next_generation."""
    algo = make_ea2c(cartpole, noise_std=0.1)
    return algo, jax.jit(algo.init)(jax.random.PRNGKey(0)), jax.jit(algo.next_generation)


def population(algo: EvolutionaryHybrid, state):
    """The learners `state`'s next generation trains."""
    return jax.jit(algo.population)(state)


def distinct_members(ea2c_paper, algo=None):
    """A state for `algo` and a 'trained' population whose members all differ.

    Every config here has the same learners, so the paper's initial state serves all of them;
    only a distribution strategy needs its own strategy state.
    """
    _, state, _ = ea2c_paper
    if algo is not None and algo.config.strategy != "paper":
        flat = ravel_pytree(state.parent.actor_params)[0]
        state = state.replace(
            strategy_state=jax.jit(algo.strategy.init)(jax.random.PRNGKey(5), flat)
        )

    def shift(x):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            return x
        return x + 0.01 * jnp.arange(x.shape[0]).reshape((-1,) + (1,) * (x.ndim - 1))

    return state, jax.tree.map(shift, population(algo or ea2c_paper[0], state))


@pytest.mark.parametrize("strategy", ["paper", "snes"])
def test_selection_picks_the_argmax_member_and_elitism_keeps_it(cartpole, ea2c_paper, strategy):
    if strategy == "paper":
        algo, _, next_generation = ea2c_paper
    else:
        algo = make_ea2c(cartpole, strategy=strategy)
        next_generation = jax.jit(algo.next_generation)
    state, trained = distinct_members(ea2c_paper, algo)
    fitness = jnp.array([10.0, 30.0, 20.0, 5.0])
    new = next_generation(state, trained, fitness, jax.random.PRNGKey(1))
    assert_trees_equal(new.parent, member(trained, 1))
    assert float(new.parent_fitness) == 30.0
    members = population(algo, new)
    assert_trees_equal(member(members, 0), new.parent)
    assert_trees_equal(algo.policy_params(new), member(trained, 1).actor_params)
    for i in range(1, 4):
        assert trees_differ(member(members, i).actor_params, new.parent.actor_params)


def test_noise_touches_only_the_actor(ea2c_paper):
    algo, _, next_generation = ea2c_paper
    state, trained = distinct_members(ea2c_paper)
    fitness = jnp.array([1.0, 2.0, 4.0, 3.0])
    new = next_generation(state, trained, fitness, jax.random.PRNGKey(1))
    parent, members = member(trained, 2), population(algo, new)
    for i in range(1, 4):
        child = member(members, i)
        assert_trees_equal(child.critic_params, parent.critic_params)
        assert_trees_equal(child.actor_opt_state, parent.actor_opt_state)
        assert_trees_equal(child.critic_opt_state, parent.critic_opt_state)
        noise = ravel_pytree(child.actor_params)[0] - ravel_pytree(parent.actor_params)[0]
        assert float(jnp.std(noise)) == pytest.approx(0.1, rel=0.2)


def test_without_elitism_every_member_is_a_noisy_copy(cartpole, ea2c_paper):
    algo = make_ea2c(cartpole, elitism=False)
    state, trained = distinct_members(ea2c_paper, algo)
    new = jax.jit(algo.next_generation)(state, trained, jnp.arange(4.0), jax.random.PRNGKey(1))
    members = population(algo, new)
    for i in range(4):
        assert trees_differ(member(members, i).actor_params, new.parent.actor_params)


def test_fitness_by_selection_metric(cartpole):
    env, env_params, spec = cartpole
    returns = jnp.array([[10.0, 50.0], [40.0, 30.0]])  # [member, update]
    expected = {"mean": [30.0, 35.0], "last": [50.0, 30.0]}
    for metric, values in expected.items():
        config = EA2CConfig(population_size=2, a2c_episodes=2, selection_metric=metric)
        algo = EvolutionaryA2C(config, env, env_params, spec.horizon)
        episodes = jnp.ones(returns.shape, jnp.int32)  # A2C: one episode per update
        fitness = algo.fitness({"train/return_mean": returns, "train/episodes": episodes}, None)
        np.testing.assert_allclose(np.asarray(fitness), values)


def test_ea2c_step_trains_every_member_then_selects(ea2c_paper):
    algo, state, _ = ea2c_paper
    new, metrics = jax.jit(algo.step)(state, jax.random.PRNGKey(3))
    assert int(metrics["train/episodes"]) == algo.episodes_per_iteration
    assert float(metrics["ea2c/fitness_best"]) == float(new.parent_fitness)
    assert float(new.parent_fitness) >= float(metrics["ea2c/fitness_mean"])
    assert_trees_equal(member(population(algo, new), 0), new.parent)
    # The parent was trained: A2C moved its critic away from the initial one.
    assert trees_differ(new.parent.critic_params, state.parent.critic_params)


# ---- vanilla E-A2C -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vanilla_step(cartpole):
    """A vanilla E-A2C (best ES update, population 4) before and after one jitted step."""
    env, env_params, spec = cartpole
    config = build_config("vanilla-ea2c", overrides={"population_size": 4, "es_update": "best"})
    algo = VanillaEA2C(config, env, env_params, spec.horizon)
    state = jax.jit(algo.init)(jax.random.PRNGKey(0))
    new, metrics = jax.jit(algo.step)(state, jax.random.PRNGKey(2))
    return algo, state, new, metrics


def test_vanilla_step_is_es_then_a2c_and_spawns_from_the_a2c_actor(vanilla_step):
    algo, state, new, metrics = vanilla_step
    es_result = algo.strategy.mean(new.strategy_state)
    start = ravel_pytree(state.learner.actor_params)[0]
    after = ravel_pytree(new.learner.actor_params)[0]
    es_move = float(jnp.linalg.norm(es_result - start))
    a2c_move = float(jnp.linalg.norm(after - es_result))
    # Best ES jumps to a candidate (std 0.1 per weight); A2C then takes a smaller Adam step.
    assert es_move > 0.5
    assert 0.0 < a2c_move < es_move
    assert int(metrics["train/episodes"]) == algo.episodes_per_iteration == 4 + 1
    assert "losses/policy" in metrics
    assert_trees_equal(algo.policy_params(new), new.learner.actor_params)
    # The critic is A2C's: the ES left it alone, the A2C update moved it.
    assert trees_differ(new.learner.critic_params, state.learner.critic_params)


def test_vanilla_jump_moves_the_actor_only_and_keeps_or_resets_adam(cartpole, vanilla_step):
    env, env_params, spec = cartpole
    keep, _, new, _ = vanilla_step
    config = dataclasses.replace(keep.config, adam_on_jump="reset")
    reset = VanillaEA2C(config, env, env_params, spec.horizon)
    learner = new.learner  # after one A2C update: Adam moments are nonzero
    target = jax.tree.map(lambda x: x + 0.5, learner.actor_params)
    for algo in (keep, reset):
        jumped = algo.jump(learner, target)
        assert_trees_equal(jumped.actor_params, target)
        assert_trees_equal(jumped.critic_params, learner.critic_params)
        assert_trees_equal(jumped.critic_opt_state, learner.critic_opt_state)
    assert_trees_equal(keep.jump(learner, target).actor_opt_state, learner.actor_opt_state)
    fresh = reset.learner.actor_opt.init(target)
    assert_trees_equal(reset.jump(learner, target).actor_opt_state, fresh)
    assert trees_differ(fresh, learner.actor_opt_state)


# ---- generic over the learner ------------------------------------------------------------------


def protocol_members(protocol: type) -> set[str]:
    """The attributes and methods a protocol declares, its protocol bases' included."""
    names = set()
    for cls in protocol.__mro__:
        if getattr(cls, "_is_protocol", False) and cls.__module__ == "evoac.algorithms.algorithm":
            names |= set(cls.__dict__.get("__annotations__", {}))
            names |= {n for n, v in cls.__dict__.items() if callable(v) and not n.startswith("_")}
    return names


class ContractOnly:
    """A learner that lends a hybrid only the members of the `Learner` protocol."""

    members = protocol_members(Learner)

    def __init__(self, learner):
        self._learner = learner

    def __getattr__(self, name):
        if name not in self.members:
            raise AttributeError(f"{name!r} is not part of the Learner contract")
        return getattr(self._learner, name)


def test_registered_hybrids_are_compositions_with_the_a2c_learner():
    assert get_entry("vanilla-ea2c").build == Composition(VanillaHybrid, A2C)
    assert get_entry("ea2c").build == Composition(EvolutionaryHybrid, A2C)
    assert {"init", "step", "with_actor", "with_obs_stats", "episodes_per_update"} <= (
        ContractOnly.members
    )


@pytest.mark.parametrize(
    ("hybrid", "algo", "overrides"),
    [
        (VanillaHybrid, "vanilla-ea2c", {"es_update": "best", "adam_on_jump": "reset"}),
        (EvolutionaryHybrid, "ea2c", {"a2c_episodes": 2, "selection_metric": "extra"}),
    ],
    ids=["vanilla", "evolutionary"],
)
def test_hybrids_use_only_the_learner_contract(cartpole, hybrid, algo, overrides):
    """A hybrid over a learner that offers nothing but the `Learner` members takes the same
    steps as the registered hybrid over A2C."""
    env, env_params, spec = cartpole
    config = build_config(algo, overrides={"population_size": 4, **overrides})
    learner = ContractOnly(A2C(project(config, A2CConfig), env, env_params, spec.horizon))
    assert isinstance(learner, Learner)
    composed = hybrid(config, env, env_params, spec.horizon, learner=learner)
    registered = get_entry(algo).build(config, env, env_params, spec.horizon)
    assert isinstance(composed, Algorithm) and type(registered) is hybrid

    def run(algo):
        def two_steps(key):
            keys = jax.random.split(key, 2)
            return jax.lax.scan(algo.step, algo.init(key), keys)

        return jax.jit(two_steps)(jax.random.PRNGKey(4))

    assert_trees_equal(run(composed), run(registered))


# ---- learning (CartPole-v0, default budgets) ---------------------------------------------------


def learn(algo: str, seeds: int, **overrides) -> dict:
    config = build_config(algo, overrides=overrides)
    # Evaluations (for early stop) every 500 episodes: the test is about first hits.
    run = RunConfig(
        algo=algo,
        num_seeds=seeds,
        max_episodes=default_budget(algo, "paper")[0],
        eval_every=500,
    )
    return train(run, config, progress=False)["aggregate"]


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["vanilla-ea2c", "ea2c"])
def test_hybrid_hits_200_in_nine_of_ten_seeds(algo):
    assert learn(algo, 16)["first_hit_rate"] >= 0.9


@pytest.mark.slow
@pytest.mark.parametrize("strategy", ["cma_es", "snes"])
def test_ea2c_learns_with_an_evosax_strategy(strategy):
    assert learn("ea2c", 4, strategy=strategy)["first_hit_rate"] == 1.0
