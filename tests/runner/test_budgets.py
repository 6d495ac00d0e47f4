"""Step budgets (`RunConfig.max_steps`) beside episode budgets: where each seed stops, what it
spent, the errors, resumption and the command line.

Every run compiles once (seconds), so the runs are module fixtures shared by the tests.
"""

import csv
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from evoac import cli
from evoac.algorithms.a2c import A2C, A2CConfig
from evoac.algorithms.algorithm import TRAIN_STEPS
from evoac.algorithms.registry import ALGORITHMS, AlgorithmEntry, register
from evoac.api import configure
from evoac.runner import RunConfig, Trainer, inspect_run, resume, train

SMALL = dict(num_seeds=2, eval_every=50, eval_episodes=5, early_stop=False)
STEP_BUDGETS = {"a2c": 1500, "es": 3000}  # about 70 iterations of 1 episode; 2-3 of 50


def curves(out: Path) -> dict[int, dict[str, np.ndarray]]:
    """Per seed, the int columns of curves.csv in iteration order."""
    with open(out / "curves.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    names = ("iteration", "train_episodes", "train_steps")
    seeds = sorted({int(r["seed"]) for r in rows})
    return {
        seed: {n: np.array([int(r[n]) for r in rows if int(r["seed"]) == seed]) for n in names}
        for seed in seeds
    }


@pytest.fixture(scope="module", params=list(STEP_BUDGETS))
def step_run(request, tmp_path_factory):
    algo = request.param
    out = tmp_path_factory.mktemp(algo)
    run = RunConfig(algo=algo, max_episodes=0, max_steps=STEP_BUDGETS[algo], **SMALL)
    return run, train(run, out=out, progress=False), curves(out)


def test_a_step_budget_stops_each_seed_after_the_iteration_that_reaches_it(step_run):
    run, summary, rows = step_run
    assert summary["max_steps"] == run.max_steps and summary["max_episodes"] == 0
    for seed in summary["per_seed"]:
        steps = rows[seed["seed"]]["train_steps"]
        assert steps[-1] >= run.max_steps  # the last iteration reached it (it may pass it)
        assert len(steps) == 1 or steps[-2] < run.max_steps  # the one before had not
        assert seed["status"] == "budget"


def test_a_step_budgeted_seed_records_exactly_what_it_spent(step_run):
    run, summary, rows = step_run
    for seed in summary["per_seed"]:
        its = rows[seed["seed"]]
        assert seed["train_steps"] == its["train_steps"][-1]  # the overshoot included
        assert seed["train_episodes"] == its["train_episodes"][-1]
        assert seed["iterations"] == len(its["iteration"]) == its["iteration"][-1]
        per_iteration = np.diff(its["train_episodes"], prepend=0)
        assert (per_iteration == summary["episodes_per_iteration"]).all()
    assert summary["train_steps_total"] == sum(p["train_steps"] for p in summary["per_seed"])


def test_episode_and_step_budgets_together_end_a_seed_at_whichever_comes_first(step_run, tmp_path):
    run, summary, _ = step_run
    alone = [p["iterations"] for p in summary["per_seed"]]
    per_iteration = summary["episodes_per_iteration"]
    cut = max(1, (min(alone) + max(alone)) // 2)  # between the seeds' ends, where they differ
    both = RunConfig(**{**run.__dict__, "max_episodes": cut * per_iteration})
    together = train(both, out=tmp_path / "both", progress=False)
    assert (
        together["max_episodes"] == cut * per_iteration and together["max_steps"] == run.max_steps
    )
    for seed, alone_its in zip(together["per_seed"], alone, strict=True):
        assert seed["iterations"] == min(alone_its, cut)
        assert seed["train_episodes"] == min(alone_its, cut) * per_iteration


class ConstantSteps:
    """A2C that says each iteration spends 64 env steps and claims 5 episodes, an estimate
    (it runs 1): the shape of a PPO iteration (num_envs x num_steps, episodes vary)."""

    steps_per_iteration = 64
    step_range = (64, 64)
    episodes_per_iteration = 5

    def __init__(self, *args):
        self.a2c = A2C(*args)

    def __getattr__(self, name):
        return getattr(self.a2c, name)

    def step(self, state, key):
        state, metrics = self.a2c.step(state, key)
        return state, {**metrics, TRAIN_STEPS: jnp.int32(self.steps_per_iteration)}


@pytest.fixture
def constant_steps():
    register(
        AlgorithmEntry("constant-steps", "A2C of 64 steps an iteration", A2CConfig, ConstantSteps)
    )
    yield "constant-steps"
    ALGORITHMS.pop("constant-steps")


def test_a_step_budget_alone_needs_no_exact_episodes_per_iteration(constant_steps):
    run = RunConfig(algo=constant_steps, max_episodes=0, max_steps=650, **SMALL)
    trainer = Trainer(run, A2CConfig())
    assert trainer.total_iterations == 11  # ceil(650 / 64): the bound is exact
    summary = train(run, A2CConfig(), progress=False)
    for seed in summary["per_seed"]:
        assert (seed["iterations"], seed["train_steps"]) == (11, 11 * 64)
        assert seed["train_episodes"] == 11  # what it ran, not 11 x 5


def test_step_budgeted_run_resumed_after_ctrl_c_gives_the_uninterrupted_results(
    tmp_path, ctrl_c_after_first_checkpoint
):
    run = RunConfig(
        algo="a2c", max_episodes=0, max_steps=1500, chunk_blocks=1, **{**SMALL, "eval_every": 10}
    )
    ref = train(run, out=tmp_path / "ref", progress=False)
    out = tmp_path / "run"
    ctrl_c_after_first_checkpoint(lambda: train(run, out=out, progress=False), out)
    assert not (out / "summary.json").exists()
    assert inspect_run(out).next_block is not None
    summary = resume(out, progress=False)
    assert summary["per_seed"] == ref["per_seed"]
    for name in ("curves.csv", "policy_params.msgpack"):
        assert (out / name).read_bytes() == (tmp_path / "ref" / name).read_bytes()


def run_main(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


BAD_BUDGETS = {
    "steps below one iteration": (["es", "--max-steps", "10"], ["--max-steps=10", "at least 50"]),
    "negative steps": (["a2c", "--max-steps", "-1"], ["--max-steps=-1", ">= 0"]),
    "no budget": (["a2c", "--max-episodes", "0"], ["--max-episodes", "--max-steps"]),
    "eval marks without steps": (["a2c", "--eval-marks", "20"], ["--eval-marks=20", "--max-steps"]),
}


@pytest.mark.parametrize("name", list(BAD_BUDGETS))
def test_bad_budgets_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, name):
    args, needles = BAD_BUDGETS[name]
    out = tmp_path / "out"
    code, _, err = run_main(["train", *args, "--out", str(out), "--quiet"], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert not out.exists()


def test_eval_marks_evaluate_every_algorithm_at_the_same_fraction_of_a_step_budget():
    """20 marks on 64,000 steps: after whole iterations of at most 3,200 steps, whatever an
    algorithm's iteration (ppo 4 x 128 steps; n-step a2c 8 x 5; ES's episodes up to 200 steps)."""
    marks = {"max_steps": 64_000, "max_episodes": 0, "eval_marks": 20, "num_seeds": 1}
    for algo, per_block in (("ppo", 3200 // 512), ("es", 3200 // 200 // 50)):
        run, config = configure(algo, marks)
        plan = Trainer(run, config).plan
        assert plan.iterations_per_block == max(1, per_block), algo
    run, config = configure("a2c", marks, {"mode": "nstep", "num_envs": 8, "num_steps": 5})
    assert Trainer(run, config).plan.iterations_per_block == 3200 // 40


def test_train_with_max_steps_alone_writes_it_in_the_summary(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "a2c", "--max-steps", "5000", "--seeds", "2", "--eval-episodes", "5"]
    cli.main([*args, "--out", str(out), "--quiet"])
    summary = json.loads((out / "summary.json").read_text())
    config = json.loads((out / "config.json").read_text())["run"]
    assert summary["max_steps"] == config["max_steps"] == 5000
    assert summary["max_episodes"] == config["max_episodes"] == 0  # no default episode budget
    for seed in summary["per_seed"]:
        assert seed["status"] == "solved" or seed["train_steps"] >= 5000


def test_a_run_directory_from_before_step_budgets_still_resumes(tmp_path):
    run = RunConfig(algo="a2c", max_episodes=40, **{**SMALL, "eval_every": 10})
    out = tmp_path / "run"
    ref = train(run, out=out, progress=False)
    config = json.loads((out / "config.json").read_text())
    del config["run"]["max_steps"]  # as written before step budgets
    (out / "config.json").write_text(json.dumps(config))
    (out / "summary.json").unlink()  # unfinished: it continues from its checkpoint
    again = train(run, out=out, progress=False, resume=True)
    assert again["per_seed"] == ref["per_seed"]
