import csv
import json
import subprocess
import sys

import pytest

from evoac.reproduce import PAPER_ALGORITHMS, TABLE_COLUMNS, report, reproduce

FIGURES_PER_RUN = ("episodes", "iterations")


@pytest.fixture(scope="module")
def small_reproduction(tmp_path_factory):
    """All five systems, 2 seeds each, a budget of a few iterations."""
    out = tmp_path_factory.mktemp("reproduce")
    paths = reproduce("CartPole-v0", num_seeds=2, out=out, max_episodes=600, progress=False)
    return out, paths


def test_reproduce_writes_both_tables_with_all_five_rows(small_reproduction):
    out, _ = small_reproduction
    with open(out / "table.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["algo"] for r in rows] == list(PAPER_ALGORITHMS)
    assert set(TABLE_COLUMNS) <= set(rows[0])
    paper = {r["algo"]: r["paper_first_hit"] for r in rows}
    assert paper == {"a2c": "266", "es": "1160", "es-best": "", "vanilla-ea2c": "226", "ea2c": ""}
    markdown = (out / "table.md").read_text()
    for algo in PAPER_ALGORITHMS:
        assert f"| {algo} | paper |" in markdown
    assert "First hit:" in markdown and "Solved:" in markdown


def test_reproduce_writes_every_figure_and_the_comparisons(small_reproduction):
    out, paths = small_reproduction
    figures = out / "figures"
    for algo in PAPER_ALGORITHMS:
        for kind in FIGURES_PER_RUN:
            png = figures / f"{algo}-paper-{kind}.png"
            assert png.stat().st_size > 5000
    assert (figures / "comparison.png").stat().st_size > 5000
    assert (figures / "first-hit-distribution.png").stat().st_size > 5000
    with open(out / "comparisons.csv", newline="") as handle:
        pairs = list(csv.DictReader(handle))
    # 10 pairs of algorithms, each on first hit and on solved.
    assert len(pairs) == 20
    assert {p["measure"] for p in pairs} == {"first_hit", "solved"}


def test_reproduce_compiles_the_next_algorithm_while_one_trains(small_reproduction):
    out, _ = small_reproduction
    summaries = [
        json.loads((out / "runs" / f"{algo}-paper" / "summary.json").read_text())
        for algo in PAPER_ALGORITHMS
    ]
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
    from evoac.envs import EvoacError

    with pytest.raises(EvoacError, match="not a finished evoac run"):
        report([tmp_path], tmp_path / "out")


def test_reproduce_rejects_an_unknown_preset_before_training(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "evoac.cli",
            "reproduce",
            "--preset",
            "nope",
            "--out",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1
    assert "nope" in result.stderr
    assert not (tmp_path / "r").exists()
