"""Batched hyperparameters (`evoac.runner.batched`): trials that differ only in batchable
numbers train as one program, each with the per-seed results of the trial run alone."""

import dataclasses
import json

import jax
import numpy as np
import pytest
from test_cli import run_main

import evoac
from evoac.algorithms.registry import ALGORITHMS, build_config
from evoac.config import FieldError
from evoac.runner import RunConfig, inspect_run, resume, train_in_memory
from evoac.runner.batched import BatchedTrainer, batchable_fields, train_batched

RUN = RunConfig(
    algo="a2c",
    num_seeds=2,
    max_episodes=80,
    eval_every=10,
    eval_episodes=3,
    early_stop=False,
    chunk_blocks=1,  # a checkpoint per block: time to press Ctrl-C after the first
)
GRID = ({"actor_lr": 0.003, "critic_lr": 0.01}, {"actor_lr": 0.03, "critic_lr": 0.03})


@pytest.fixture(scope="module")
def configs():
    return [build_config("a2c", overrides=values) for values in GRID]


@pytest.fixture(scope="module")
def alone(configs):
    """The files of each trial run alone, as `train` writes them."""
    return [train_in_memory(RUN, config, progress=False) for config in configs]


@pytest.fixture(scope="module")
def batched(tmp_path_factory, configs):
    outs = [tmp_path_factory.mktemp("batch") / f"trial{i}" for i in range(len(configs))]
    return outs, train_batched(RUN, configs, outs, progress=False)


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_batchable_field_traces(algo):
    """Each algorithm's step and init run with all its batchable fields traced at once (a
    field used in Python control flow or numpy would fail here)."""
    from evoac.algorithms.a2c import NSTEP_ONLY

    base = build_config(algo)
    fields = batchable_fields(algo)
    if getattr(base, "mode", None) == "episodic":  # a2c's rollout fields: its nstep mode's
        fields -= set(NSTEP_ONLY)
    assert fields, f"{algo} has no batchable field"
    other = dataclasses.replace(base, **{f: getattr(base, f) / 2 + 1e-3 for f in fields})
    run = RunConfig(algo=algo, num_seeds=1, max_episodes=1000, eval_every=1000)
    batch = BatchedTrainer(run, [base, other])
    assert set(batch.lane_values) == fields

    def init_and_step(lane_values, key):
        algorithm = batch.algorithm_for(lane_values)
        return algorithm.step(algorithm.init(key), key)

    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    jax.eval_shape(jax.vmap(init_and_step), batch.lane_values, keys)


def test_batched_trials_equal_each_trial_run_alone(batched, alone):
    """Bitwise: the same curves.csv and per-seed results as each trial trained alone."""
    outs, summaries = batched
    for out, summary, files in zip(outs, summaries, alone, strict=True):
        assert (out / "curves.csv").read_text() == files["curves.csv"]
        assert summary["per_seed"] == json.loads(files["summary.json"])["per_seed"]
        assert summary["batch"]["trials"] == 2
        assert summary["batch"]["fields"] == ["actor_lr", "critic_lr"]


def test_each_trial_of_a_batch_is_an_ordinary_run_directory(batched, alone):
    outs, summaries = batched
    for out, summary, files in zip(outs, summaries, alone, strict=True):
        assert json.loads((out / "config.json").read_text()) == json.loads(files["config.json"])
        assert {p.name for p in out.iterdir()} == set(files)
        assert evoac.load_run(out).summary == summary
        assert inspect_run(out).finished


def test_a_batch_over_a_shape_changing_field_is_refused(tmp_path, configs):
    wider = dataclasses.replace(configs[0], actor_hidden=(64,))
    with pytest.raises(FieldError, match=r"actor_hidden=.* is not batchable"):
        train_batched(RUN, [configs[0], wider], [tmp_path / "a", tmp_path / "b"])
    assert not list(tmp_path.iterdir())  # nothing written


def test_resuming_a_batch_resumes_all_its_trials(
    tmp_path, configs, alone, ctrl_c_after_first_checkpoint
):
    """Interrupted, then one trial continued alone and the batch resumed: every trial ends
    with the results of an uninterrupted run (a finished trial is left as it is)."""
    outs = [tmp_path / "trial0", tmp_path / "trial1"]
    run_batch = lambda: train_batched(RUN, configs, outs, progress=False)  # noqa: E731
    ctrl_c_after_first_checkpoint(run_batch, outs[-1])
    assert not any((out / "summary.json").exists() for out in outs)

    resume(outs[0], progress=False)  # a batch's trial resumes alone too
    summaries = train_batched(RUN, configs, outs, progress=False, resume=True)
    for out, summary, files in zip(outs, summaries, alone, strict=True):
        assert (out / "curves.csv").read_text() == files["curves.csv"]
        assert summary["per_seed"] == json.loads(files["summary.json"])["per_seed"]
    assert train_batched(RUN, configs, outs, progress=False, resume=True) == summaries


@pytest.mark.parametrize(
    ("batch", "message"),
    [
        ("actor_hidden=8,16", "--batch actor_hidden is not batchable for a2c"),
        ("actor_lr=0.01,x", "--batch actor_lr='x' is not a valid float"),
        ("actor_lr=", "--batch 'actor_lr=' is not of the form field=a,b,c"),
        ("actor_lr=0.01,0.01", "gives a value more than once"),
    ],
)
def test_train_batch_refuses_bad_input_in_one_line(tmp_path, batch, message):
    code, _, err = run_main(["train", "a2c", "--batch", batch, "--out", str(tmp_path / "o")])
    assert code == 2
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "o").exists()


def test_train_batch_writes_a_run_directory_per_value(tmp_path):
    """A batch over gamma agrees with the trial alone to rounding: the batch's float32 gamma
    has other powers than float64's (benchmarks: at 0.99, the episodes of 4 seeds agree for
    the first 183 to 200 of 200 iterations, then drift; at 0.9 they agree bitwise)."""
    args = ["train", "a2c", "--seeds", "2", "--max-episodes", "20", "--eval-every", "10"]
    args += ["--eval-episodes", "3", "--quiet", "--out", str(tmp_path)]
    code, printed, err = run_main([*args, "--batch", "gamma=0.9,0.99"])
    assert code == 0, err
    outs = [tmp_path / "gamma=0.9", tmp_path / "gamma=0.99"]
    for out in outs:
        assert evoac.load_run(out).summary["batch"]["fields"] == ["gamma"]
        assert f"results: {out}" in printed
    assert "(the batch's, shared by its 2 trials)" in printed
    alone = evoac.train(
        "a2c", seeds=2, max_episodes=20, eval_every=10, eval_episodes=3, gamma=0.99, progress=False
    )
    batched = evoac.load_run(outs[1]).curves
    assert batched["return_mean"].size == 40  # 2 seeds x 20 iterations
    np.testing.assert_allclose(batched["return_mean"], alone.curves["return_mean"], rtol=1e-6)
