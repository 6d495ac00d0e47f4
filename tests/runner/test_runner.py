"""Runner accounting, determinism, and independence from batch and chunk size.

Every run here compiles once (seconds), so the runs are module fixtures shared by the tests.
"""

import csv
import json
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

from evoac.algorithms.registry import build_config
from evoac.errors import EvoacError
from evoac.runner import (
    CURVE_COLUMNS,
    History,
    RunConfig,
    Trainer,
    resume,
    seed_group_size,
    split_devices,
    train,
)

TIMING_KEYS = {"wall_time_s", "compile_time_s", "steps_per_s"}


def run(out: Path, algo_overrides: dict | None = None, **run_fields):
    """Train into `out`; return the summary, the curve rows, and the policy parameters."""
    config = RunConfig(**run_fields)
    algo_config = build_config(config.algo, config.preset, algo_overrides)
    summary = train(config, algo_config, out=out, progress=False)
    with open(out / "curves.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    params = serialization.msgpack_restore((out / "policy_params.msgpack").read_bytes())
    return summary, rows, params


def seed_rows(rows, seed):
    return [r for r in rows if int(r["seed"]) == seed]


def column(rows, name, kind=int):
    return np.array([kind(r[name]) for r in rows])


def without_timing(summary):
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


# 170 episodes of population 50 is 3 generations: the budget is never overspent.
ES_RUN = dict(algo="es", num_seeds=2, max_episodes=170, eval_every=50, eval_episodes=5)
# A2C with 2 episodes per update, 8 seeds: 20 iterations, 4 evaluation blocks.
A2C_RUN = dict(algo="a2c", num_seeds=8, max_episodes=41, eval_every=10, eval_episodes=5)
A2C_OVERRIDES = {"episodes_per_update": 2}


@pytest.fixture(scope="module")
def es_run(tmp_path_factory):
    return run(tmp_path_factory.mktemp("es"), early_stop=False, **ES_RUN)


@pytest.fixture(scope="module")
def a2c_batch(tmp_path_factory):
    return run(tmp_path_factory.mktemp("a2c8"), A2C_OVERRIDES, **A2C_RUN)


def test_es_uses_population_times_generations_episodes(es_run):
    summary, rows, _ = es_run
    population, generations = 50, 3
    assert summary["episodes_per_iteration"] == population
    for entry in summary["per_seed"]:
        assert entry["train_episodes"] == population * generations
        assert entry["iterations"] == generations
        curve = seed_rows(rows, entry["seed"])
        np.testing.assert_array_equal(column(curve, "iteration"), [1, 2, 3])
        np.testing.assert_array_equal(column(curve, "train_episodes"), [50, 100, 150])


def test_es_train_steps_are_the_candidates_episode_lengths(es_run):
    summary, rows, _ = es_run
    for entry in summary["per_seed"]:
        curve = seed_rows(rows, entry["seed"])
        steps = column(curve, "train_steps")
        assert steps[-1] == entry["train_steps"]
        # CartPole pays 1 per step: a generation's steps are its returns summed
        per_generation = np.diff(steps, prepend=0)
        np.testing.assert_allclose(per_generation, column(curve, "return_mean", float) * 50)
        assert entry["train_steps"] < entry["train_episodes"] * 200  # padding not counted
    assert summary["train_steps_total"] == sum(p["train_steps"] for p in summary["per_seed"])


def test_a2c_uses_episodes_per_update_per_iteration(a2c_batch):
    summary, rows, _ = a2c_batch
    assert summary["episodes_per_iteration"] == 2
    for entry in summary["per_seed"]:
        curve = seed_rows(rows, entry["seed"])
        iterations = entry["iterations"]
        assert entry["train_episodes"] == 2 * iterations
        np.testing.assert_array_equal(column(curve, "iteration"), np.arange(1, iterations + 1))
        np.testing.assert_array_equal(
            column(curve, "train_episodes"), 2 * column(curve, "iteration")
        )
        if entry["status"] != "solved":
            assert iterations == 20  # 41 // 2: the whole budget, and never more


def test_a2c_train_steps_equal_sum_of_episode_lengths(a2c_batch):
    summary, rows, _ = a2c_batch
    for entry in summary["per_seed"]:
        curve = seed_rows(rows, entry["seed"])
        lengths = column(curve, "return_mean", float) * 2  # two episodes, reward 1 per step
        assert entry["train_steps"] == pytest.approx(lengths.sum())
        np.testing.assert_allclose(column(curve, "train_steps"), np.cumsum(lengths))


def test_curves_have_one_row_per_seed_per_iteration(a2c_batch):
    summary, rows, _ = a2c_batch
    assert [c for c in rows[0] if c in CURVE_COLUMNS] == list(CURVE_COLUMNS)
    assert len(rows) == sum(p["iterations"] for p in summary["per_seed"])
    evaluated = [r for r in rows if r["eval_return_mean"] != ""]
    # evaluation every 10 episodes = every 5 iterations, at the end of each block
    assert {int(r["iteration"]) % 5 for r in evaluated} == {0}
    assert summary["eval_episodes_total"] == 5 * len(evaluated)


def test_same_seed_same_summary(a2c_batch, tmp_path):
    again = run(tmp_path, A2C_OVERRIDES, **A2C_RUN)
    assert without_timing(again[0]) == without_timing(a2c_batch[0])
    assert again[1] == a2c_batch[1]
    assert jax.tree.all(jax.tree.map(np.array_equal, again[2], a2c_batch[2]))


def test_seed_alone_and_chunk_size_do_not_change_results(a2c_batch, tmp_path):
    """Seed k alone, in chunks of 3 blocks, equals seed k of the 8-seed run in chunks of 1.

    One run checks both properties (each run compiles for seconds). 4 blocks in chunks of 3:
    the second chunk runs past the end and must skip its extra block cleanly.
    """
    k = 3
    alone_run = A2C_RUN | {"seed": k, "num_seeds": 1, "chunk_blocks": 3}
    batch_trainer = Trainer(RunConfig(**A2C_RUN), build_config("a2c", "paper", A2C_OVERRIDES))
    assert (batch_trainer.total_blocks, batch_trainer.chunk_blocks) == (4, 1)
    alone = run(tmp_path, A2C_OVERRIDES, **alone_run)
    summary, rows, params = a2c_batch
    assert alone[0]["seeds"] == [k]
    assert alone[0]["per_seed"][0] == summary["per_seed"][k]
    assert alone[1] == seed_rows(rows, k)
    # Parameters agree to float rounding only: XLA may order a batched matmul's sums differently.
    single = jax.tree.map(lambda x: x[0], alone[2])
    batched = jax.tree.map(lambda x: x[k], params)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), single, batched
    )


def test_a_listed_seed_trains_as_in_a_range_and_resume_keeps_the_list(a2c_batch, tmp_path):
    """Seeds 6 and 3 as a list: each equals its seed of the 0..7 run; the summary, curves and
    config record the ids, and a resumed run keeps them."""
    out = tmp_path / "listed"
    listed = run(out, A2C_OVERRIDES, **(A2C_RUN | {"seed_ids": (6, 3)}))
    summary, rows, params = a2c_batch
    assert listed[0]["seeds"] == [6, 3]
    assert [p["seed"] for p in listed[0]["per_seed"]] == [6, 3]
    for i, seed in enumerate([6, 3]):
        assert listed[0]["per_seed"][i] == summary["per_seed"][seed]
        assert seed_rows(listed[1], seed) == seed_rows(rows, seed)
        jax.tree.map(
            lambda a, b, i=i, seed=seed: np.testing.assert_allclose(
                a[i], b[seed], rtol=1e-5, atol=1e-6
            ),
            listed[2],
            params,
        )
    record = json.loads((out / "config.json").read_text())["run"]
    assert (record["seed_ids"], record["num_seeds"]) == ([6, 3], 2)
    (out / "summary.json").unlink()  # as if killed before the end: resume finishes it
    resumed = resume(out, progress=False)
    assert without_timing(resumed) | {"resumes": 0} == without_timing(listed[0]) | {"resumes": 0}


def test_seeds_split_over_the_most_devices_that_divide_them():
    assert len(jax.devices()) == 2  # conftest: configure_jax(cpu_devices=2)
    assert [split_devices(n) for n in (1, 2, 7, 8, 100)] == [1, 2, 1, 2, 2]
    assert split_devices(8, requested=1) == 1
    with pytest.raises(EvoacError, match="devices=2 does not divide the 7 seeds"):
        split_devices(7, requested=2)
    with pytest.raises(EvoacError, match="devices=3 but this process has 2"):
        split_devices(6, requested=3)


def assert_same_results(got, expected):
    """Per-seed results and curves equal; parameters to float rounding (another program)."""
    assert got[0]["per_seed"] == expected[0]["per_seed"]
    assert got[1] == expected[1]
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), got[2], expected[2]
    )


def test_one_device_gives_the_results_of_two(a2c_batch, tmp_path):
    """The 8 seeds on 2 devices (4 each) equal the same 8 seeds on one device."""
    one = run(tmp_path, A2C_OVERRIDES, **A2C_RUN, devices=1)
    assert (a2c_batch[0]["devices"], one[0]["devices"]) == (2, 1)
    assert_same_results(one, a2c_batch)


def test_seed_groups_hold_about_64_parallel_episodes():
    # (seeds per device, parallel episodes per seed) -> seeds side by side
    assert seed_group_size(50, 1) == 50  # a2c, vanilla-ea2c: all of them
    assert seed_group_size(50, 0) == 50  # es, es-best: queued candidates do not count
    assert seed_group_size(50, 50) == 1  # ea2c: one seed at a time
    assert seed_group_size(50, 2) == 25  # the largest divisor of 50 up to 32
    assert seed_group_size(7, 10) == 1
    assert seed_group_size(50, 50, requested=10) == 10
    with pytest.raises(EvoacError, match="seed_group=3 does not divide the 50 seeds"):
        seed_group_size(50, 1, requested=3)


@pytest.mark.parametrize(
    ("algo", "overrides", "group"),
    [
        ("a2c", None, 50),
        ("es", None, 50),  # one queue for all of a device's seeds
        ("vanilla-ea2c", None, 50),
        ("es", {"obs_norm": True}, 1),  # explores: one lane per candidate, side by side
        ("ea2c", None, 1),  # 50 learners a seed
    ],
)
def test_default_seed_groups_of_the_algorithms(algo, overrides, group):
    trainer = Trainer(RunConfig(algo=algo, num_seeds=100), build_config(algo, "paper", overrides))
    assert (trainer.num_devices, trainer.seed_group) == (2, group)


def test_seeds_in_groups_give_the_results_of_all_side_by_side(a2c_batch, tmp_path):
    """4 seeds a device, stepped one at a time, give the results of all 4 side by side."""
    grouped = run(tmp_path, A2C_OVERRIDES, **A2C_RUN, seed_group=1)
    assert (a2c_batch[0]["seed_group"], grouped[0]["seed_group"]) == (4, 1)
    assert_same_results(grouped, a2c_batch)


def test_start_makes_the_carries_its_abstract_shapes_promise(a2c_batch):
    """`start` compiles the initialisation beside the chunk, the chunk from the abstract
    carries; the host-side stop flags agree with the traced ones."""
    trainer = Trainer(RunConfig(**A2C_RUN), build_config("a2c", "paper", A2C_OVERRIDES))
    abstract = trainer.abstract_carries()
    carries, compiled, seconds = trainer.start()
    assert seconds == 0.0  # the fixture's run compiled both programs in this process
    assert jax.tree.structure(abstract) == jax.tree.structure(carries)
    for want, got in zip(jax.tree.leaves(abstract), jax.tree.leaves(carries), strict=True):
        assert (want.shape, want.dtype, want.sharding) == (got.shape, got.dtype, got.sharding)
    carries = carries.replace(diverged=carries.diverged.at[2].set(True))
    on_host = trainer.training_on_host(carries)
    np.testing.assert_array_equal(on_host, np.asarray(jax.vmap(trainer._training)(carries)))
    assert list(on_host) == [True, True, False] + [True] * 5
    # the compiled chunk takes the carries made in place (no resharding, no recompile)
    carries, _ = compiled(carries, np.int32(0))
    assert int(np.asarray(carries.iteration)[0]) == trainer.iterations_per_block


def test_a_failed_confirmation_keeps_a_passing_evaluation_from_solving():
    """Fixed rows: solved is the first evaluation that passes and whose confirmation passes."""
    history = History.from_rows(
        [
            {"seed": 0, "train_episodes": 50, "eval_return_mean": -120.0},
            {"seed": 0, "train_episodes": 100, "eval_return_mean": -109.0,
             "confirm_return_mean": -112.0},
            {"seed": 0, "train_episodes": 150, "eval_return_mean": -108.0,
             "confirm_return_mean": -109.5},
            {"seed": 1, "train_episodes": 50, "eval_return_mean": -109.0},  # no confirmation
        ]
    )  # fmt: skip
    history.mark_solved(0, -110.0)
    history.mark_solved(1, -110.0)
    assert history.solved == {0: 150, 1: 50}


def test_confirmation_is_charged_only_where_an_evaluation_passed(tmp_path):
    """es-best on CartPole passes its 5-episode evaluations early; each pass costs 20 more."""
    summary, rows, _ = run(
        tmp_path, algo="es-best", num_seeds=2, max_episodes=1000, eval_every=50, eval_episodes=5,
        early_stop=False, confirm_episodes=20,
    )  # fmt: skip
    assert summary["confirm_episodes"] == 20
    for seed in summary["per_seed"]:
        mine = [r for r in seed_rows(rows, seed["seed"]) if r["eval_return_mean"] != ""]
        confirmed = [r for r in mine if r["confirm_return_mean"] != ""]
        passed = [r for r in mine if float(r["eval_return_mean"]) >= 195.0]
        assert confirmed == passed and passed  # confirmed exactly where the evaluation passed
        assert seed["eval_episodes"] == 5 * len(mine) + 20 * len(confirmed)
        first = next(
            r for r in confirmed if float(r["confirm_return_mean"]) >= 195.0
        )  # the first pass whose confirmation holds is the solve
        assert seed["solved_episodes"] == int(first["train_episodes"])


def test_mountaincar_confirms_by_default_and_cartpole_does_not():
    mountaincar = Trainer(
        RunConfig(algo="es", env_id="MountainCar-v0"), build_config("es", "paper")
    )
    cartpole = Trainer(RunConfig(algo="es"), build_config("es", "paper"))
    off = Trainer(
        RunConfig(algo="es", env_id="MountainCar-v0", confirm_episodes=0),
        build_config("es", "paper"),
    )
    assert (mountaincar.confirm_episodes, cartpole.confirm_episodes, off.confirm_episodes) == (
        500,
        0,
        0,
    )
