"""E-PPO: the two hybrids over the PPO learner, their configs and presets, members whose
rollouts finish no episode, and learning CartPole-v1 (and running on Pendulum-v1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac import api
from evoac.algorithms import algorithm
from evoac.algorithms.hybrids import (
    Composition,
    EvolutionaryHybrid,
    VanillaHybrid,
    pooled_return_mean,
)
from evoac.algorithms.ppo import NO_RETURN, PPO
from evoac.algorithms.registry import build_config, get_entry, resolve_preset
from evoac.envs import make_env
from evoac.runner import RunConfig, train


def test_registered_eppo_hybrids_are_compositions_over_ppo():
    assert get_entry("vanilla-eppo").build == Composition(VanillaHybrid, PPO)
    assert get_entry("eppo").build == Composition(EvolutionaryHybrid, PPO)


def test_presets_follow_ppos_per_env_settings():
    for name in ("vanilla-eppo", "eppo"):
        pendulum, ppo_pendulum = (
            build_config(name, env_id="Pendulum-v1"),
            build_config("ppo", "pendulum"),
        )
        assert (pendulum.num_steps, pendulum.learning_rate, pendulum.norm_reward) == (
            ppo_pendulum.num_steps, ppo_pendulum.learning_rate, True,
        )  # fmt: skip
        assert resolve_preset(name, "paper", "CartPole-v1") == "cleanrl"
        cartpole = build_config(name, env_id="CartPole-v1")
        assert (cartpole.num_steps, cartpole.actor_hidden, cartpole.activation) == (
            128, (64, 64), "tanh",
        )  # fmt: skip
        mountaincar = build_config(name, env_id="MountainCarContinuous-v0")
        assert mountaincar == build_config(name, "mountaincar")
        assert mountaincar.obs_norm and mountaincar.novelty_weight > 0
    assert build_config("eppo", "mountaincar").selection_common


def test_vanilla_eppo_gives_the_es_and_ppo_their_own_learning_rates(cartpole):
    env, env_params, spec = cartpole
    config = build_config(
        "vanilla-eppo", overrides={"learning_rate": 1e-3, "es_learning_rate": 0.05}
    )
    algo = get_entry("vanilla-eppo").build(config, env, env_params, spec.horizon)
    assert algo.es.config.learning_rate == 0.05
    assert algo.learner.config.learning_rate == 1e-3
    assert build_config("vanilla-eppo").es_learning_rate == build_config("es").learning_rate


def test_the_default_budget_is_500k_env_steps():
    run, _ = api.configure("eppo", {"env_id": "MountainCarContinuous-v0"})
    assert (run.max_steps, run.max_episodes) == (500_000, 0)
    run, _ = api.configure("eppo", {"max_episodes": 100})
    assert (run.max_steps, run.max_episodes) == (0, 100)


def test_pooled_return_mean_weights_by_episodes_and_falls_back_where_none_finished():
    means = jnp.array([[10.0, NO_RETURN, 40.0], [NO_RETURN, NO_RETURN, NO_RETURN], [7.0, 7.0, 5.0]])
    counts = jnp.array([[1, 0, 3], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(pooled_return_mean(means, counts), [32.5, NO_RETURN, 5.0])


@pytest.fixture(scope="module")
def short_mountaincar():
    """MountainCarContinuous-v0 cut at 40 steps: PPO rollouts of 16 steps end an episode in some
    generations and none in others."""
    env, env_params, spec = make_env("MountainCarContinuous-v0")
    return env, env_params.replace(max_steps_in_episode=40), 40


@pytest.mark.parametrize("selection", ["mean", "extra"])
def test_eppo_metrics_stay_finite_where_members_finish_no_episode(short_mountaincar, selection):
    env, env_params, horizon = short_mountaincar
    overrides = {"population_size": 3, "num_envs": 2, "num_steps": 16, "num_minibatches": 2}
    overrides |= {"update_epochs": 1, "selection_metric": selection, "novelty_weight": 0.1}
    config = build_config("eppo", "mountaincar", overrides)
    algo = get_entry("eppo").build(config, env, env_params, horizon)

    def run(key):
        return jax.lax.scan(algo.step, algo.init(key), jax.random.split(key, 8))[1]

    metrics = jax.jit(run)(jax.random.PRNGKey(0))
    episodes = np.asarray(metrics[algorithm.TRAIN_EPISODES])
    for name, values in metrics.items():
        assert np.isfinite(np.asarray(values)).all(), name
    if selection == "mean":  # training episodes only: generations that end none
        assert (episodes == 0).any() and (episodes > 0).any()
        steps = np.asarray(metrics[algorithm.TRAIN_STEPS])
        np.testing.assert_array_equal(steps, 3 * 2 * 16)
    else:
        assert (episodes >= 3).all()
    returns = np.asarray(metrics[algorithm.TRAIN_RETURN_MEAN])
    assert (returns[np.cumsum(episodes) > 0] > NO_RETURN).all()
    assert np.isfinite(np.asarray(metrics[algorithm.EXPLORE_NOVELTY_MEAN])).all()


# ---- running and learning ----------------------------------------------------------------------


def train_small(algo: str, env_id: str, steps: int, seeds: int = 4, **overrides):
    run = RunConfig(
        algo=algo, env_id=env_id, num_seeds=seeds, max_episodes=0, max_steps=steps,
        eval_every=10**9, early_stop=False, preset=resolve_preset(algo, "paper", env_id),
    )  # fmt: skip
    return train(run, build_config(algo, run.preset, overrides), progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["vanilla-eppo", "eppo"])
def test_eppo_hybrids_learn_cartpole_v1(algo):
    summary = train_small(algo, "CartPole-v1", 120_000, population_size=4)
    final = np.array([seed["final_eval_return"] for seed in summary["per_seed"]])
    # A random policy scores about 22; measured: 245-500 (eppo), 386-476 (vanilla-eppo).
    assert np.median(final) >= 200 and final.min() >= 100, final


@pytest.mark.parametrize("algo", ["vanilla-eppo", "eppo"])
def test_eppo_hybrids_run_on_pendulum(algo):
    summary = train_small(algo, "Pendulum-v1", 20_000, seeds=2, population_size=4)
    assert summary["preset"] == "pendulum"
    env, env_params, spec = make_env("Pendulum-v1")
    config = build_config(algo, "pendulum", {"population_size": 4})
    most = get_entry(algo).build(config, env, env_params, 200).step_range[1]
    for seed in summary["per_seed"]:  # stopped after the iteration that reached the budget
        assert 20_000 <= seed["train_steps"] < 20_000 + most
        assert np.isfinite(seed["final_eval_return"])
