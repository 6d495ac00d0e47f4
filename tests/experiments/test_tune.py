"""`evoac sweep --sampler tpe`: optuna's TPE and pruners over real runs, resumable; the
runner's `stop_when` that pruning uses."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from evoac.api import configure
from evoac.cli import main
from evoac.experiments import sweep
from evoac.experiments.sweep.tune import intermediate_values
from evoac.runner import train

# 6 trials of a2c's actor_lr on held-out seeds, 10 evaluations each, median pruning.
SPEC = {
    "algo": "a2c",
    "sampler": "tpe",
    "pruner": "median",
    "sample": 6,
    "ranges": {"actor_lr": {"low": 1e-5, "high": 0.1, "log": True}},
    "seed": 1000,
    "seeds": 4,
    "max_episodes": 200,
    "eval_every": 20,
    "eval_episodes": 10,
    "early_stop": False,
    "devices": 1,
}
EVALUATIONS = 10


@pytest.fixture(scope="module")
def tuned(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tune") / "tpe"
    sweep.sweep(SPEC, out, echo=lambda _: None)
    return out


def record_of(sweep_dir: Path) -> dict:
    return json.loads((sweep_dir / "sweep.json").read_text())


def test_each_trial_is_told_its_objective_and_a_pruned_one_stops_early(tuned):
    record = record_of(tuned)
    assert len(record["trials"]) == SPEC["sample"]
    states = []
    for trial in record["trials"]:
        told = record["tuning"][trial["name"]]
        run_dir = sweep.trial_dir(tuned, sweep.Trial.from_record(trial))
        assert trial["seeds"] == [1000, 1001, 1002, 1003]
        assert set(trial["point"]) == {"actor_lr"} and 1e-5 <= trial["point"]["actor_lr"] <= 0.1
        states.append(told["state"])
        if told["state"] == "complete":
            summary = json.loads((run_dir / "summary.json").read_text())
            finals = [s["final_eval_return"] for s in summary["per_seed"]]
            assert told["value"] == pytest.approx(sum(finals) / len(finals))
            assert len(told["intermediate"]) == EVALUATIONS
        else:
            assert told["state"] == "pruned"
            assert not (run_dir / "summary.json").exists()
            assert (run_dir / "summary.partial.json").exists()
            assert len(told["intermediate"]) < EVALUATIONS
    assert "pruned" in states and states[:4] == ["complete"] * 4  # the median pruner's warm-up
    best = (tuned / "best.md").read_text()
    values = [record["tuning"][t["name"]]["value"] for t in record["trials"]]
    complete = [v for v, s in zip(values, states, strict=True) if s == "complete"]
    assert f"| 1 | complete | {max(complete):.2f} |" in best
    assert len((tuned / "sweep.csv").read_text().splitlines()) == 1 + SPEC["sample"]


def test_a_resumed_tuning_asks_and_tells_as_an_uninterrupted_one(tuned, tmp_path):
    """Killed after trial 4 had started: trials 5-6 never asked, trial 4 midway."""
    out = tmp_path / "resumed"
    shutil.copytree(tuned, out)
    record = record_of(out)
    for trial in record["trials"][3:]:
        shutil.rmtree(sweep.trial_dir(out, sweep.Trial.from_record(trial)))
    fourth = record["trials"][3]["name"]
    record["tuning"][fourth] |= {"state": "running", "value": None, "intermediate": {}}
    for trial in record["trials"][4:]:
        del record["tuning"][trial["name"]]
    record["trials"] = record["trials"][:4]
    (out / "sweep.json").write_text(json.dumps(record))
    (out / "best.md").unlink()
    sweep.sweep_resume(out, echo=lambda _: None)
    assert record_of(out) == record_of(tuned)
    assert (out / "best.md").read_text() == (tuned / "best.md").read_text()


def test_evoac_plot_writes_a_tunings_report_again(tuned, tmp_path):
    main(["plot", str(tuned), "--out", str(tmp_path / "again")])
    for name in ("best.md", "sweep.csv"):
        assert (tmp_path / "again" / name).read_text() == (tuned / name).read_text()


def test_stop_when_ends_a_run_unfinished_with_its_partial_summary(tmp_path):
    run, config = configure(
        "a2c", {"num_seeds": 2, "max_episodes": 200, "eval_every": 20, "eval_episodes": 10,
                "early_stop": False, "chunk_blocks": 1, "devices": 1},
    )  # fmt: skip
    seen = []

    def stop_at_third(history) -> bool:
        seen.append(intermediate_values(history))
        return len(seen) == 3

    summary = train(run, config, tmp_path / "run", progress=False, stop_when=stop_at_third)
    assert summary["stopped"] and summary["partial"]
    assert len(seen) == 3 and list(seen[-1]) == [1, 2, 3]
    assert summary["blocks_done"] < summary["total_blocks"]
    assert not (tmp_path / "run" / "summary.json").exists()
    assert (tmp_path / "run" / "checkpoint.msgpack").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sampler", "grid"], "sampler='grid' is not allowed; expected random or tpe"),
        (["--sampler", "tpe", "--pruner", "hyperband"], "pruner='hyperband' is not allowed"),
        (["--pruner", "median"], "pruner is for sampler=tpe (--sampler tpe)"),
        (["--sampler", "tpe"], "ranges are sampled only with sample=N >= 1 (--sample)"),
        (
            ["--sampler", "tpe", "--sample", "2", "--workers", "2"],
            "--sampler tpe runs its trials one after another here",
        ),
        (
            ["--sampler", "tpe", "--sample", "2", "--objective", "speed"],
            "objective='speed' is not allowed; expected final_return, mean_eval_return",
        ),
        (
            ["--sampler", "tpe", "--sample", "2", "--range", "nope=1:2"],
            "nope=1.0 is not a field of A2CConfig",
        ),
    ],
)
def test_bad_tuning_input_is_one_line_exit_2_and_nothing_written(args, message, tmp_path, capsys):
    out = tmp_path / "sweep"
    base = ["sweep", "--algo", "a2c", "--range", "actor_lr=0.001:0.1:log", "--seeds", "2"]
    with pytest.raises(SystemExit) as exit_info:
        main([*base, *args, "--max-episodes", "20", "--out", str(out)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and err.count("\n") == 1, err
    assert not out.exists()
