"""The contracts: every registered algorithm is an `Algorithm` that runs jitted and vmapped and
reports the metrics the runner reads; every learner of a hybrid is a `Learner`; every strategy
is a `Strategy`."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac import networks
from evoac.algorithms import algorithm
from evoac.algorithms.a2c import A2C, A2CConfig
from evoac.algorithms.algorithm import (
    TRAIN_EPISODES,
    TRAIN_RETURN_MAX,
    TRAIN_RETURN_MEAN,
    TRAIN_STEPS,
    Algorithm,
    Learner,
    Strategy,
    source_return_max,
)
from evoac.algorithms.registry import ALGORITHMS, build_config, get_entry
from evoac.algorithms.strategies import make_strategy, strategy_names
from evoac.envs import env_dims

SMALL = {"population_size": 4, "a2c_episodes": 1, "ppo_updates": 1}
"""Overrides (where a config has the field) that keep every algorithm's compile small."""


def test_metric_names_are_the_ones_the_runner_reads():
    assert (TRAIN_EPISODES, TRAIN_STEPS) == ("train/episodes", "train/steps")
    assert (TRAIN_RETURN_MEAN, TRAIN_RETURN_MAX) == ("train/return_mean", "train/return_max")
    assert algorithm.EXPLORE_FINAL_OBS == "explore/final_obs"
    assert source_return_max("es_candidate") == "train/return_max/es_candidate"


@pytest.mark.parametrize("env_id", ["CartPole-v0", "Pendulum-v1"])
@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_algorithm_satisfies_the_contract(name, env_id, request):
    env, env_params, spec = request.getfixturevalue(
        {"CartPole-v0": "cartpole", "Pendulum-v1": "pendulum"}[env_id]
    )
    obs_dim, action_size = env_dims(env, env_params)
    entry = get_entry(name)
    fields = {f.name for f in dataclasses.fields(entry.config_cls)}
    config = build_config(name, overrides={k: v for k, v in SMALL.items() if k in fields})
    algo = entry.build(config, env, env_params, spec.horizon)
    assert isinstance(algo, Algorithm)
    assert algo.config == config
    if hasattr(algo, "learner"):
        assert isinstance(algo.learner, Learner)
    sources = algo.episode_sources
    assert sources and len(set(sources)) == len(sources)
    assert algo.parallel_episodes >= 0 and algo.episodes_per_iteration >= 1

    def run(key):
        init_key, step_key = jax.random.split(key)
        state, metrics = jax.lax.scan(algo.step, algo.init(init_key), jax.random.split(step_key, 2))
        return algo.policy_params(state), metrics

    params, metrics = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(0), 2))
    required = {TRAIN_EPISODES, TRAIN_STEPS, TRAIN_RETURN_MEAN, TRAIN_RETURN_MAX}
    if len(sources) > 1:
        required |= {source_return_max(source) for source in sources}
    assert required <= set(metrics)
    host = {key: np.asarray(metrics[key]) for key in required}
    assert all(value.shape == (2, 2) for value in host.values())  # [seed, iteration]
    episodes, steps = host[TRAIN_EPISODES], host[TRAIN_STEPS]
    fewest, most = algo.step_range
    assert ((fewest <= steps) & (steps <= most)).all() and (8 * episodes <= steps).all()
    # Fixed-length rollouts (PPO and its hybrids) count only the episodes that ended in them.
    if not getattr(algo, "learner", algo).steps_per_iteration:
        np.testing.assert_array_equal(episodes, algo.episodes_per_iteration)
        assert (steps <= spec.horizon * episodes).all()
    assert (host[TRAIN_RETURN_MEAN] <= host[TRAIN_RETURN_MAX] + 1e-4).all()
    if len(sources) > 1:
        best = np.max([host[source_return_max(source)] for source in sources], axis=0)
        np.testing.assert_array_equal(best, host[TRAIN_RETURN_MAX])

    # The policy: the actor's variables, per seed, acting through the distribution.
    template = networks.param_template(algo.actor, obs_dim)
    assert jax.tree.structure(params) == jax.tree.structure(template)
    for leaf, shape in zip(jax.tree.leaves(params), jax.tree.leaves(template), strict=True):
        assert leaf.shape == (2, *shape.shape)
    obs = jax.random.normal(jax.random.PRNGKey(1), (16, obs_dim))
    actions = jax.vmap(
        lambda p: algo.distribution.act(algo.actor, p, obs, jax.random.PRNGKey(2), True)
    )(params)
    assert algo.actor.out_dim == algo.distribution.out_dim == action_size
    if spec.action_space == "discrete":
        assert actions.shape == (2, 16) and jnp.isin(actions, jnp.arange(2)).all()
    else:  # the mean actions, unclipped (the env clips), as floats
        assert actions.shape == (2, 16, action_size) and actions.dtype == jnp.float32
        assert bool(jnp.isfinite(actions).all())


def test_a2c_is_a_learner(cartpole):
    env, env_params, spec = cartpole
    assert isinstance(A2C(A2CConfig(), env, env_params, spec.horizon), Learner)


@pytest.mark.parametrize(
    ("name", "selection"),
    [("paper", "weighted"), ("paper", "best")]
    + [(name, "weighted") for name in strategy_names() if name != "paper"],
)
def test_every_strategy_satisfies_the_contract(name, selection):
    strategy = make_strategy(name, selection=selection, population_size=8, std=0.1, num_dims=6)
    assert isinstance(strategy, Strategy)
    assert strategy.population_size == 8


def test_the_runner_refuses_a_registration_that_misses_the_contract():
    from evoac.algorithms.registry import AlgorithmEntry, register
    from evoac.errors import EvoacError
    from evoac.runner import RunConfig, Trainer

    class NoSources:  # an A2C that forgot `episode_sources`
        def __init__(self, *args):
            self.a2c = A2C(*args)

        def __getattr__(self, name):
            if name == "episode_sources":
                raise AttributeError(name)
            return getattr(self.a2c, name)

    register(AlgorithmEntry("no-sources", "A2C without episode sources", A2CConfig, NoSources))
    try:
        with pytest.raises(
            EvoacError,
            match="not an evoac.algorithms.algorithm.Algorithm: it lacks episode_sources",
        ):
            Trainer(RunConfig(algo="no-sources", num_seeds=1, max_episodes=5), A2CConfig())
    finally:
        ALGORITHMS.pop("no-sources")
