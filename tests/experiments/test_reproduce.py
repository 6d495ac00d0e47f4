import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from evoac import cli
from evoac.analysis import load_run, survival
from evoac.analysis.survival import UNITS
from evoac.experiments.reproduce import TABLE_COLUMNS, report, reproduce

FIGURES_PER_RUN = ("episodes", "iterations")
# (algo, variant) of the runs: both variants where candidates choose, else the one there is.
RUNS = [
    ("a2c", "sampled"),
    ("es", "greedy"),
    ("es", "sampled"),
    ("es-best", "greedy"),
    ("es-best", "sampled"),
    ("vanilla-ea2c", "greedy"),
    ("vanilla-ea2c", "sampled"),
    ("ea2c", "sampled"),
]


@pytest.fixture(scope="module")
def small_reproduction(tmp_path_factory):
    """All five systems in every variant, 2 seeds each, a budget of a few iterations."""
    out = tmp_path_factory.mktemp("reproduce")
    paths = reproduce(
        "CartPole-v0", num_seeds=2, out=out, preset="paper", max_episodes=600, progress=False
    )
    return out, paths


def _summaries(out):
    return {
        (algo, variant): json.loads(
            (out / "runs" / f"{algo}-paper-{variant}" / "summary.json").read_text()
        )
        for algo, variant in RUNS
    }


def test_reproduce_writes_a_row_per_run_and_unit_with_the_censored_statistics(
    small_reproduction,
):
    out, _ = small_reproduction
    with open(out / "table.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == list(TABLE_COLUMNS)
    assert [(r["algo"], r["variant"], r["unit"]) for r in rows] == [
        (algo, variant, unit) for algo, variant in RUNS for unit in UNITS
    ]
    assert {r["budget"] for r in rows if r["unit"] == "episodes"} == {"600.0"}  # one budget
    by = {(r["algo"], r["variant"], r["unit"]): r for r in rows}
    assert by["es", "greedy", "iterations"]["budget"] == "12.0"  # 600 episodes / 50
    for row in rows:
        assert 0 <= float(row["first_hit_rate"]) <= 1
        # Every seed counts: the restricted mean is there even where no seed got there.
        assert 0 < float(row["first_hit_rmst"]) <= float(row["budget"])
        if float(row["first_hit_rate"]) < 0.5:
            assert row["first_hit_km_median"] == ""  # not reached: no median
    paper = {
        (r["algo"], r["variant"]): r["paper_first_hit"] for r in rows if r["unit"] == "episodes"
    }
    assert paper["a2c", "sampled"] == "266" and paper["es", "sampled"] == "1160"
    assert paper["ea2c", "sampled"] == ""
    markdown = (out / "table.md").read_text()
    for algo, variant in RUNS:
        assert f"| {algo} | paper | {variant} |" in markdown
    assert "First hit:" in markdown and "right-censored" in markdown


def test_a_preset_counted_in_steps_runs_its_step_budget_at_marks_beside_the_paper(tmp_path):
    """CartPole-v0's default: the paper's episodic A2C beside rl-zoo's n-step A2C, this one on
    its own step budget, evaluated at STEP_EVAL_MARKS marks, and both in steps too."""
    from evoac.experiments.reproduce import DEFAULT_PRESETS

    assert DEFAULT_PRESETS["CartPole-v0"] == "paper,rlzoo"
    reproduce(
        "CartPole-v0", num_seeds=2, out=tmp_path, algorithms=("a2c",), max_episodes=100,
        max_steps=4000, progress=False,
    )  # fmt: skip
    summary = json.loads((tmp_path / "runs" / "a2c-rlzoo-sampled" / "summary.json").read_text())
    config = json.loads((tmp_path / "runs" / "a2c-rlzoo-sampled" / "config.json").read_text())
    assert config["run"]["max_steps"] == 4000 and config["run"]["max_episodes"] == 0
    assert config["run"]["eval_marks"] == 500 and config["algo_config"]["mode"] == "nstep"
    paper = json.loads((tmp_path / "runs" / "a2c-paper-sampled" / "config.json").read_text())
    assert paper["run"]["max_episodes"] == 100 and paper["run"]["eval_every"] == 1
    for seed in summary["per_seed"]:
        assert seed["status"] == "solved" or seed["train_steps"] >= 4000
    with open(tmp_path / "table.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    steps = {r["preset"]: r for r in rows if r["unit"] == "steps"}
    assert set(steps) == {"paper", "rlzoo"} and float(steps["rlzoo"]["budget"]) == 4000
    assert "| a2c | rlzoo | sampled | 2 |" in (tmp_path / "table.md").read_text()


def test_reproduce_writes_every_figure_the_comparisons_and_the_verdict(small_reproduction):
    out, paths = small_reproduction
    figures = out / "figures"
    for algo, variant in RUNS:
        for kind in FIGURES_PER_RUN:
            png = figures / f"{algo}-paper-{variant}-{kind}.png"
            assert png.stat().st_size > 5000
    for name in ("comparison", "first-hit-distribution", "comparison-steps"):
        assert (figures / f"{name}.png").stat().st_size > 5000
    for unit in UNITS:
        assert (figures / f"survival-{unit}.png").stat().st_size > 5000
    with open(out / "comparisons.csv", newline="") as handle:
        pairs = list(csv.DictReader(handle))
    # 28 pairs of runs, on first hit and on solved, in three units.
    assert len(pairs) == 28 * 2 * 3
    assert {p["unit"] for p in pairs} == set(UNITS)
    iterations = [p for p in pairs if p["unit"] == "iterations" and "ea2c (" in p["b"]]
    assert {p["budget"] for p in iterations if p["b"].startswith("ea2c")} == {"2.0"}
    verdict = (out / "verdict.md").read_text()
    assert "ES is the slowest" in verdict and "E-A2C converges quickest" in verdict
    assert verdict in (out / "comparisons.md").read_text()


def test_every_seed_has_its_first_hit_source_and_bounds(small_reproduction):
    out, _ = small_reproduction
    sources = {
        "a2c": {"a2c_episode"},
        "es": {"es_candidate"},
        "es-best": {"es_candidate"},
        "vanilla-ea2c": {"es_candidate", "a2c_episode", "es_candidate+a2c_episode"},
        "ea2c": {"member_training"},
    }
    for (algo, _), summary in _summaries(out).items():
        per_iteration = summary["episodes_per_iteration"]
        for seed in summary["per_seed"]:
            assert "first_hit_source" in seed
            if seed["first_hit_episodes"] is None:
                assert seed["first_hit_source"] is None
                continue
            assert seed["first_hit_source"] in sources[algo]
            lower = seed["first_hit_episodes"] - per_iteration + 1
            assert seed["first_hit_episodes_lower"] == lower
            assert seed["first_hit_steps_lower"] <= seed["first_hit_steps"]


def test_a2c_and_a_hybrid_are_evaluated_at_the_same_marks_in_each_unit(small_reproduction):
    out, _ = small_reproduction
    for algo, variant in (("a2c", "sampled"), ("vanilla-ea2c", "greedy")):
        run = load_run(out / "runs" / f"{algo}-paper-{variant}")
        assert run.summary["iterations_per_evaluation"] == 1
        trained = ~np.isnan(run.curves["train_episodes"])
        # Iterations: an evaluation after every iteration a seed trained.
        assert np.array_equal(~np.isnan(run.curves["eval_return_mean"]), trained)
        # Episodes: solved is read at the same marks for both.
        solved = survival.times(run, "solved", "episodes").events
        assert all(v % survival.SOLVED_MARKS == 0 for v in solved if v is not None)


def test_reproduce_compiles_the_next_algorithm_while_one_trains(small_reproduction):
    out, _ = small_reproduction
    summaries = list(_summaries(out).values())
    assert summaries[0]["compiled_ahead_s"] == 0.0  # the first compiles in its own run
    for summary in summaries[1:]:
        assert summary["compile_time_s"] == 0.0 and summary["compiled_ahead_s"] > 0.0


def test_plot_redraws_from_saved_results_only(small_reproduction, tmp_path):
    out, _ = small_reproduction
    redraw = tmp_path / "redraw"
    result = subprocess.run(
        [sys.executable, "-m", "evoac.cli", "plot", str(out), "--out", str(redraw)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert (redraw / "table.csv").read_text() == (out / "table.csv").read_text()
    assert (redraw / "figures" / "comparison.png").stat().st_size > 5000


def test_report_rejects_a_directory_that_is_not_a_run(tmp_path):
    from evoac.errors import EvoacError

    with pytest.raises(EvoacError, match="not a finished evoac run"):
        report([tmp_path], tmp_path / "out")


def test_a_budget_below_one_iteration_of_any_algorithm_is_refused_before_training(tmp_path, capsys):
    """ea2c's paper iteration is 250 episodes: 200 is refused in one line, nothing written,
    though the algorithms before it in the list could train on it."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(
            ["reproduce", "--seeds", "2", "--max-episodes", "200", "--out", str(tmp_path / "r")]
        )
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1, err
    assert "--max-episodes=200 is below one iteration of ea2c" in err
    assert not (tmp_path / "r").exists()


def test_reproduce_rejects_an_unknown_preset_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["reproduce", "--preset", "nope", "--out", str(tmp_path / "r")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert "nope" in err
    assert not (tmp_path / "r").exists()


def test_reproduce_into_a_run_with_other_seeds_says_what_is_there_and_keeps_it(
    small_reproduction, capsys
):
    out, _ = small_reproduction
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["reproduce", "--seeds", "3", "--max-episodes", "600", "--out", str(out)])
    line = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and "\n" not in line
    for text in ("a finished 2-seed reproduce of CartPole-v0", "--seeds 2 there, 3 here"):
        assert text in line, line
    assert "another --out" in line and "--overwrite would delete" in line
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
