"""`evoac reproduce --suite`: the E-PPO suite restricted to one environment, tiny budgets."""

import csv
import json
import sys

import pytest

from evoac import cli
from evoac.experiments.suites import EPPO, SUITES

MCC = "MountainCarContinuous-v0"


@pytest.fixture(scope="module")
def small_suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("suite")
    argv = ["reproduce", "--suite", "eppo", "--envs", MCC, "--seeds", "2", "--max-steps", "12000"]
    cli.main([*argv, "--out", str(out), "--quiet"])
    return out


def test_the_suite_states_its_seeds_budgets_and_environments():
    assert SUITES["eppo"] is EPPO and EPPO.algorithms == ("ppo", "vanilla-eppo", "eppo")
    assert [env.env_id for env in EPPO.envs] == [MCC, "brax/inverted_pendulum", "brax/hopper"]
    assert all(env.num_seeds >= 3 and env.max_steps >= 100_000 for env in EPPO.envs)
    assert EPPO.envs[0].presets == {
        "ppo": "cleanrl",
        "vanilla-eppo": "mountaincar",
        "eppo": "mountaincar",
    }
    assert EPPO.envs[0].baselines == (("ppo", "rlzoo"),)  # the plain learner at rl-zoo's settings


def test_every_algorithm_trains_the_same_seeds_for_the_same_env_steps(small_suite):
    runs = small_suite / MCC / "runs"
    summaries = {d.name: json.loads((d / "summary.json").read_text()) for d in runs.iterdir()}
    assert set(summaries) == {
        "ppo-cleanrl",
        "vanilla-eppo-mountaincar",
        "eppo-mountaincar",
        "ppo-rlzoo",
    }
    for summary in summaries.values():
        assert (summary["max_steps"], summary["max_episodes"], summary["seeds"]) == (
            12000,
            0,
            [0, 1],
        )
        for seed in summary["per_seed"]:
            assert seed["train_steps"] >= 12000 or seed["status"] == "solved"


def test_the_suite_writes_tables_comparisons_and_figures_in_env_steps(small_suite):
    env_out = small_suite / MCC
    table = (env_out / "table.md").read_text()
    assert "first hit: steps, KM median [95% CI]" in table and "final return: IQM" in table
    assert all(f"| {algo} |" in table for algo in EPPO.algorithms)
    with open(env_out / "table.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["algo"], r["preset"]) for r in rows] == [
        ("ppo", "cleanrl"),
        ("vanilla-eppo", "mountaincar"),
        ("eppo", "mountaincar"),
        ("ppo", "rlzoo"),
    ]
    assert {r["unit"] for r in rows} == {"steps"} and {r["budget"] for r in rows} == {"12000.0"}
    with open(env_out / "comparisons.csv") as handle:
        pairs = list(csv.DictReader(handle))
    assert len(pairs) == 6 * 2 and {p["unit"] for p in pairs} == {"steps"}  # 6 pairs x 2 measures
    assert "P(A < B)" in table
    for figure in ("comparison-steps.png", "survival-steps.png"):
        assert (env_out / "figures" / figure).stat().st_size > 0
    assert f"## {MCC}" in (small_suite / "suite.md").read_text()
    assert "P(A > B) on final return" in table  # the comparison for envs with no solve score


def test_evoac_plot_redraws_a_suite_from_its_results_files(small_suite, tmp_path):
    cli.main(["plot", str(small_suite), "--out", str(tmp_path / "again")])
    again = (tmp_path / "again" / "suite.md").read_text()
    assert again == (small_suite / "suite.md").read_text()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--suite", "eppo"], "brax/inverted_pendulum needs Brax, the brax extra"),
        (["--suite", "eppo", "--envs", "CartPole-v1"], "--envs 'CartPole-v1' is not in suite eppo"),
        (["--suite", "nope"], "--suite 'nope' is unknown; valid suites: eppo"),
        (["--envs", MCC], "--envs goes with --suite"),
        (["--suite", "eppo", "--max-steps", "0"], "--max-steps=0 is out of range"),
    ],
    ids=["unavailable-env", "env-not-in-suite", "unknown-suite", "envs-alone", "bad-budget"],
)
def test_bad_suite_arguments_fail_in_one_line_before_training(
    tmp_path, capsys, monkeypatch, argv, message
):
    monkeypatch.setitem(sys.modules, "brax", None)  # as if the brax extra were not installed
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["reproduce", *argv, "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and "\n" not in err and message in err, err
    assert not (tmp_path / "r").exists()
