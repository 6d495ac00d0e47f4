"""Exploration for sparse rewards: novelty archive, observation normaliser, their hooks."""

from __future__ import annotations

import csv
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from evoac import exploration, networks
from evoac.algorithms.a2c import A2C
from evoac.algorithms.es import ES, ESConfig
from evoac.algorithms.hybrids import Composition, EvolutionaryHybrid, VanillaHybrid
from evoac.algorithms.registry import ALGORITHMS, EA2CConfig, VanillaEA2CConfig, build_config
from evoac.envs import make_env, rollout
from evoac.exploration import (
    Moments,
    archive_init,
    archive_insert,
    batch_moments,
    mix_fitness,
    novelty,
    novelty_fitness,
    obs_stats_init,
    reduce_moments,
    tied_centered_ranks,
    update_obs_stats,
)
from evoac.policy import load_run
from evoac.runner import RunConfig, train

VanillaEA2C = Composition(VanillaHybrid, A2C)
EvolutionaryA2C = Composition(EvolutionaryHybrid, A2C)

RNG = np.random.default_rng(0)
ARCHIVE = RNG.normal(size=(7, 3)).astype(np.float32) * np.array([1.0, 10.0, 0.1], np.float32)
QUERIES = RNG.normal(size=(4, 3)).astype(np.float32)


def numpy_novelty(archive: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    scale = archive.std(0)
    out = []
    for q in queries:
        dist = np.sqrt((((q - archive) / scale) ** 2).sum(-1))
        out.append(np.sort(dist)[: min(k, len(archive))].mean())
    return np.asarray(out)


def filled_archive(entries: np.ndarray, size: int) -> exploration.NoveltyArchive:
    return archive_insert(archive_init(size, entries.shape[1]), jnp.asarray(entries))


@pytest.mark.parametrize("k", [1, 3, 7, 20])
def test_novelty_is_the_mean_distance_to_the_k_nearest_scaled_entries(k):
    archive = filled_archive(ARCHIVE, size=10)  # 3 empty slots must not count
    got = np.asarray(novelty(archive, jnp.asarray(QUERIES), k))
    np.testing.assert_allclose(got, numpy_novelty(ARCHIVE, QUERIES, k), rtol=1e-5)


def test_novelty_of_an_empty_archive_is_zero_and_an_entry_has_zero_novelty():
    empty = archive_init(5, 3)
    np.testing.assert_array_equal(np.asarray(novelty(empty, jnp.asarray(QUERIES), 3)), 0.0)
    archive = filled_archive(ARCHIVE, size=7)
    assert float(novelty(archive, jnp.asarray(ARCHIVE[2:3]), 1)[0]) == pytest.approx(0.0)


def test_archive_is_a_ring_buffer():
    archive = archive_init(4, 1)
    archive = archive_insert(archive, jnp.array([[1.0], [2.0], [3.0]]))
    assert int(archive.count) == 3
    np.testing.assert_array_equal(np.asarray(archive.valid), [True, True, True, False])
    archive = archive_insert(archive, jnp.array([[4.0], [5.0]]))  # wraps: 5 overwrites 1
    assert int(archive.count) == 5
    np.testing.assert_array_equal(np.asarray(archive.entries[:, 0]), [5.0, 2.0, 3.0, 4.0])
    archive = archive_insert(archive, jnp.arange(10.0, 16.0)[:, None])  # more than it holds
    assert sorted(np.asarray(archive.entries[:, 0]).tolist()) == [12.0, 13.0, 14.0, 15.0]
    assert int(archive.count) == 11
    assert bool(archive.valid.all())


def test_tied_ranks_share_their_average_and_novelty_orders_a_plateau():
    ranks = np.asarray(tied_centered_ranks(jnp.array([-200.0, -150.0, -200.0, -200.0])))
    np.testing.assert_allclose(ranks, [-1 / 6, 0.5, -1 / 6, -1 / 6], atol=1e-6)
    # Every return tied (all episodes timed out): only novelty orders the candidates.
    fitness = mix_fitness(jnp.full(4, -200.0), jnp.array([0.3, 0.1, 0.9, 0.5]), 0.1)
    assert np.argsort(np.asarray(fitness)).tolist() == [1, 0, 3, 2]
    # A small weight does not overturn clear return differences.
    fitness = mix_fitness(jnp.array([-100.0, -120.0, -200.0]), jnp.array([0.0, 0.5, 1.0]), 0.1)
    assert np.argsort(np.asarray(fitness)).tolist() == [2, 1, 0]


def test_observation_statistics_match_numpy_over_masked_batches():
    obs = RNG.normal(loc=[5.0, -0.5], scale=[2.0, 0.01], size=(3, 40, 2)).astype(np.float32)
    mask = RNG.random((3, 40)) < 0.7
    stats = obs_stats_init(2)
    for batch, valid in zip(obs, mask, strict=True):
        stats = update_obs_stats(stats, batch_moments(jnp.asarray(batch), jnp.asarray(valid)))
    rows = obs[mask]
    assert float(stats["count"]) == len(rows)
    np.testing.assert_allclose(np.asarray(stats["mean"]), rows.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(stats["var"]), rows.var(0), rtol=1e-4)
    # Moments per batch, combined in one go, are the same.
    per_batch = jax.vmap(batch_moments)(jnp.asarray(obs), jnp.asarray(mask))
    total = reduce_moments(per_batch)
    np.testing.assert_allclose(np.asarray(total.mean), rows.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(total.m2) / len(rows), rows.var(0), rtol=1e-4)
    # An empty batch changes nothing.
    empty = Moments(jnp.float32(0.0), jnp.zeros(2), jnp.zeros(2))
    same = update_obs_stats(stats, empty)
    for name in stats:
        np.testing.assert_array_equal(np.asarray(same[name]), np.asarray(stats[name]))


def test_episode_summaries_are_the_rollouts_episodes():
    env, params, spec = make_env("MountainCar-v0")

    def policy(obs, key):
        return jax.random.randint(key, (), 0, 3)

    key = jax.random.PRNGKey(3)
    summary = jax.jit(
        lambda k: exploration.episode_summaries(env, params, policy, k, spec.horizon, 3)
    )(key)
    for i, k in enumerate(jax.random.split(key, 3)):
        traj = rollout(env, params, policy, k, spec.horizon)
        valid = np.asarray(traj.valid)
        rows = np.asarray(traj.obs)[valid]
        assert float(summary.returns[i]) == float(traj.episode_return)
        assert int(summary.lengths[i]) == valid.sum()
        final = np.asarray(traj.next_obs)[valid][-1]
        np.testing.assert_array_equal(np.asarray(summary.final_obs[i]), final)
        np.testing.assert_allclose(np.asarray(summary.moments.mean[i]), rows.mean(0), rtol=1e-5)
        np.testing.assert_allclose(
            np.asarray(summary.moments.m2[i]), rows.var(0) * len(rows), rtol=1e-3, atol=1e-9
        )


def test_novelty_fitness_is_jittable_and_vmappable():
    archives = jax.vmap(lambda e: filled_archive(e, 10))(jnp.stack([ARCHIVE, -ARCHIVE]))
    returns = jnp.array([[-200.0, -200.0, -150.0, -200.0]] * 2)
    queries = jnp.stack([QUERIES, QUERIES * 2])
    batched = jax.jit(jax.vmap(lambda a, r, q: novelty_fitness(a, r, q, 0.2, 3)))
    fitness, new_archives, novelties = batched(archives, returns, queries)
    for i in range(2):
        archive = jax.tree.map(lambda x, i=i: x[i], archives)
        f, a, n = novelty_fitness(archive, returns[i], queries[i], 0.2, 3)
        np.testing.assert_allclose(np.asarray(fitness[i]), np.asarray(f), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(novelties[i]), np.asarray(n), rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(new_archives.entries[i]), np.asarray(a.entries))
    assert new_archives.count.tolist() == [11, 11]


def test_normalising_networks_init_the_same_params_and_stop_gradients():
    plain = networks.make_actor((8,), 3, "tanh")
    normed = networks.make_actor((8,), 3, "tanh", obs_norm=True)
    key = jax.random.PRNGKey(0)
    variables = networks.init_params(normed, key, 2)
    assert set(variables) == {"params", exploration.OBS_NORM}
    for a, b in zip(
        jax.tree.leaves(variables["params"]),
        jax.tree.leaves(networks.init_params(plain, key, 2)["params"]),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    stats = {
        "count": jnp.float32(10.0),
        "mean": jnp.array([1.0, -2.0]),
        "var": jnp.array([4.0, 0.25]),
    }
    variables = exploration.set_obs_stats(variables, stats)
    obs = jnp.array([3.0, -1.0])
    expected = plain.apply({"params": variables["params"]}, jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(normed.apply(variables, obs)), np.asarray(expected), 1e-5)
    grads = jax.grad(lambda v: normed.apply(v, obs).sum())(variables)
    for leaf in jax.tree.leaves(grads[exploration.OBS_NORM]):
        assert not np.asarray(leaf).any()


def test_exploration_is_off_by_default_and_adds_no_state_then():
    for name, entry in ALGORITHMS.items():
        for preset in entry.presets:
            if preset in ("mountaincar", "brax", "rlzoo"):  # presets that normalise observations
                continue
            config = build_config(name, preset)
            assert not getattr(config, "obs_norm", False), (name, preset)
            assert getattr(config, "novelty_weight", 0.0) == 0.0, (name, preset)
    env, params, spec = make_env("CartPole-v0")
    es = ES(ESConfig(), env, params, spec.horizon)
    state = es.init(jax.random.PRNGKey(0))
    # The leaves are the strategy's alone: checkpoints of earlier versions still load.
    assert len(jax.tree.leaves(state)) == len(jax.tree.leaves(state.strategy))


def small(config_cls, **values):
    base = {"actor_hidden": (8,), "activation": "tanh", "population_size": 6}
    return dataclasses.replace(config_cls(), **base, **values)


@pytest.mark.parametrize(
    "build, config",
    [
        (ES, small(ESConfig, obs_norm=True, novelty_weight=0.2, antithetic=True)),
        (VanillaEA2C, small(VanillaEA2CConfig, obs_norm=True, novelty_weight=0.2)),
        (
            EvolutionaryA2C,
            small(EA2CConfig, obs_norm=True, novelty_weight=0.2, a2c_episodes=1),
        ),
        (
            EvolutionaryA2C,
            small(
                EA2CConfig,
                obs_norm=True,
                novelty_weight=0.2,
                a2c_episodes=1,
                selection_metric="extra",
                selection_episodes=2,
                selection_common=True,
            ),
        ),
    ],
    ids=["es", "vanilla-ea2c", "ea2c", "ea2c-extra"],
)
def test_exploring_step_is_jittable_vmappable_and_updates_its_state(build, config):
    env, params, spec = make_env("MountainCar-v0")
    algo = build(config, env, params, spec.horizon)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    states = jax.vmap(algo.init)(keys)

    def run(state, key):
        return jax.lax.scan(algo.step, state, jax.random.split(key, 2))

    batched, metrics = jax.jit(jax.vmap(run))(states, keys)
    assert metrics["explore/novelty_mean"].shape == (2, 2)
    single, _ = jax.jit(run)(jax.tree.map(lambda x: x[1], states), keys[1])
    for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
        np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b), rtol=1e-4, atol=1e-6)
    archive = batched.archive
    assert (np.asarray(archive.count) > 0).all()
    stats = exploration.get_obs_stats(jax.vmap(algo.policy_params)(batched))
    assert (np.asarray(stats["count"]) > 0).all()
    assert (np.asarray(stats["var"]) != 1.0).all()


def test_normalisation_is_saved_with_the_policy_and_applied_by_load_policy(tmp_path):
    run = RunConfig(
        algo="es",
        env_id="MountainCar-v0",
        num_seeds=2,
        max_episodes=60,
        eval_every=60,
        eval_episodes=5,
    )
    config = small(ESConfig, obs_norm=True, novelty_weight=0.2)
    train(run, config, out=tmp_path / "run", progress=False)
    trained = load_run(tmp_path / "run")
    restored = serialization.msgpack_restore(
        (tmp_path / "run" / "policy_params.msgpack").read_bytes()
    )
    assert exploration.OBS_NORM in restored
    assert (restored[exploration.OBS_NORM]["count"] > 0).all()
    policy = trained.policy(seed=1)
    obs = np.array([-0.5, 0.01], np.float32)
    variables = trained.params_of(1)
    actor = networks.make_actor((8,), 3, "tanh")
    stats = variables[exploration.OBS_NORM]
    normalised = (obs - stats["mean"]) / np.sqrt(stats["var"] + 1e-8)
    expected = actor.apply({"params": variables["params"]}, jnp.asarray(normalised))
    np.testing.assert_allclose(policy.logits(obs), np.asarray(expected), rtol=1e-4, atol=1e-6)


def test_exploration_makes_ea2c_leave_the_mountaincar_plateau():
    """A fixed-seed run: the plain hybrid never reaches the flag, the exploring one does."""
    run = RunConfig(
        algo="ea2c",
        env_id="MountainCar-v0",
        seed=0,
        num_seeds=2,
        max_episodes=1200,
        eval_every=1200,
        eval_episodes=20,
        early_stop=False,
    )
    explore = build_config("ea2c", "mountaincar")
    plain = dataclasses.replace(explore, obs_norm=False, novelty_weight=0.0)
    results = {}
    for name, config in (("plain", plain), ("explore", explore)):
        summary = train(run, config, progress=False)
        results[name] = [p["final_eval_return"] for p in summary["per_seed"]]
    assert max(results["plain"]) == -200.0
    assert min(results["explore"]) > -200.0
    assert np.mean(results["explore"]) > np.mean(results["plain"]) + 30


def test_reproduce_falls_back_to_paper_for_algorithms_without_the_preset(tmp_path):
    from evoac.errors import EvoacError
    from evoac.experiments.reproduce import reproduce

    reproduce(
        "MountainCar-v0",
        num_seeds=1,
        out=tmp_path / "r",
        preset="mountaincar",
        algorithms=("a2c", "es"),
        max_episodes=50,  # the settings of the next test: the two runs they share compile once
        variants=("sampled",),  # the presets are the point here, not both candidate actions
        progress=False,
    )
    assert _runs_in_table(tmp_path / "r") == [("a2c", "paper"), ("es", "mountaincar")]
    with pytest.raises(EvoacError, match="not defined for any"):
        reproduce("MountainCar-v0", out=tmp_path / "x", preset="mountaincar", algorithms=("a2c",))
    assert not (tmp_path / "x").exists()


def test_reproduce_on_mountaincar_runs_the_paper_presets_beside_the_exploration_ones(tmp_path):
    from evoac.experiments.reproduce import reproduce

    reproduce(
        "MountainCar-v0",
        num_seeds=1,
        out=tmp_path / "r",
        algorithms=("a2c", "es"),
        max_episodes=50,
        max_steps=2000,
        variants=("sampled",),
        progress=False,
    )
    assert _runs_in_table(tmp_path / "r") == [
        ("a2c", "paper"),
        ("a2c", "rlzoo"),
        ("es", "paper"),
        ("es", "mountaincar"),
    ]


def _runs_in_table(out):
    """The (algo, preset) of a reproduce's table.csv, in order (one row per unit, variant)."""
    with open(out / "table.csv", newline="") as handle:
        rows = [(r["algo"], r["preset"]) for r in csv.DictReader(handle)]
    return list(dict.fromkeys(rows))


def test_archive_and_statistics_are_checkpointed_and_resume_exactly(
    tmp_path, ctrl_c_after_first_checkpoint
):
    from evoac.runner import resume

    run = RunConfig(
        algo="es",
        env_id="MountainCar-v0",
        num_seeds=2,
        max_episodes=48,
        eval_every=12,
        eval_episodes=3,
        early_stop=False,
        chunk_blocks=1,
    )
    config = small(ESConfig, obs_norm=True, novelty_weight=0.2)
    ref = train(run, config, out=tmp_path / "ref", progress=False)
    out = tmp_path / "run"
    ctrl_c_after_first_checkpoint(lambda: train(run, config, out=out, progress=False), out)
    assert not (out / "summary.json").exists()
    assert resume(out, progress=False)["per_seed"] == ref["per_seed"]
    saved = [(d / "policy_params.msgpack").read_bytes() for d in (out, tmp_path / "ref")]
    assert saved[0] == saved[1]
