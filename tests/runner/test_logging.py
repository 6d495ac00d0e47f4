"""Experiment logging (`--log tensorboard|wandb`) and runs that can be read while they run
(curves.csv and summary.partial.json at every checkpoint).

Everything trains for real; TensorBoard's own reader (`EventAccumulator`) reads the event
files, and the kill test stops an `evoac train` subprocess with SIGKILL.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evoac import cli
from evoac.algorithms.registry import build_config
from evoac.errors import EvoacError
from evoac.runner import History, RunConfig, curves_csv, resume, train
from evoac.runner.history import CurvesFile
from evoac.runner.loggers import LogSettings, _row_quantiles, iteration_scalars
from evoac.runner.rundir import PARTIAL_SUMMARY_FILE

# 2 seeds, 6 evaluation blocks of 20 iterations, one block per chunk: 6 checkpoints.
SMALL = dict(
    algo="a2c", num_seeds=2, max_episodes=120, eval_every=20, eval_episodes=5,
    early_stop=False, chunk_blocks=1,
)  # fmt: skip
SMALL_FLAGS = [
    "--seeds", "2", "--max-episodes", "120", "--eval-every", "20", "--eval-episodes", "5",
    "--no-early-stop", "--chunk-blocks", "1",
]  # fmt: skip


def read_curves(run_dir: Path) -> list[dict]:
    with open(run_dir / "curves.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def curve_means(rows: list[dict], column: str) -> dict[int, float]:
    """`{iteration: mean over seeds}` of a curves.csv column, where it has values."""
    by_iteration: dict[int, list[float]] = {}
    for row in rows:
        if row[column] != "":
            by_iteration.setdefault(int(row["iteration"]), []).append(float(row[column]))
    return {it: float(np.mean(values)) for it, values in by_iteration.items()}


def tensorboard_scalars(logdir: Path):
    """TensorBoard's own reader of a log directory, loaded with every scalar it holds."""
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    events = accumulator.EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    events.Reload()
    return events


def assert_logged_once_as_in_curves(run_dir: Path) -> None:
    """Every iteration is in the event files once, its means over seeds those of curves.csv."""
    events = tensorboard_scalars(run_dir / "tensorboard")
    rows = read_curves(run_dir)
    for tag, column in (
        ("charts/return_mean", "return_mean"),
        ("eval/return_mean", "eval_return_mean"),
    ):
        logged = events.Scalars(tag)
        steps = [e.step for e in logged]
        assert steps == sorted(set(steps)), f"{tag}: an iteration logged twice or out of order"
        expected = curve_means(rows, column)
        assert steps == sorted(expected)
        np.testing.assert_allclose(
            [e.value for e in logged], [expected[s] for s in steps], rtol=1e-6
        )  # TensorBoard keeps float32


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A finished small run that logged to TensorBoard, per seed too."""
    pytest.importorskip("tensorboardX")
    out = tmp_path_factory.mktemp("logged") / "run"
    log = LogSettings(("tensorboard",), per_seed=True)
    train(RunConfig(**SMALL), build_config("a2c"), out, progress=False, log=log)
    return out


def test_tensorboard_event_files_load_with_the_expected_tags(logged_run):
    events = tensorboard_scalars(logged_run / "tensorboard")
    tags = set(events.Tags()["scalars"])
    over_seeds = {"charts/return_mean", "charts/return_max", "eval/return_mean", "losses/policy"}
    for tag in over_seeds:
        assert {tag, f"{tag}_q25", f"{tag}_q75"} <= tags
    assert {"charts/train_steps", "charts/train_episodes", "charts/seeds_training"} <= tags
    assert {"perf/steps_per_s", "losses/value", "losses/entropy"} <= tags
    for seed in (0, 1):
        assert {f"seed_{seed}/charts/return_mean", f"seed_{seed}/losses/policy"} <= tags
    # The step is the iteration: 120 iterations of one episode; a rate once per chunk.
    assert [e.step for e in events.Scalars("charts/return_mean")] == list(range(1, 121))
    assert [e.step for e in events.Scalars("perf/steps_per_s")] == [20, 40, 60, 80, 100, 120]
    assert all(e.value > 0 for e in events.Scalars("perf/steps_per_s"))
    assert_logged_once_as_in_curves(logged_run)


def test_per_seed_tags_hold_each_seeds_curve(logged_run):
    events = tensorboard_scalars(logged_run / "tensorboard")
    rows = [r for r in read_curves(logged_run) if r["seed"] == "1"]
    logged = events.Scalars("seed_1/charts/train_steps")
    assert [e.value for e in logged] == [float(r["train_steps"]) for r in rows]


def test_config_json_records_the_logging_for_resume(logged_run):
    record = json.loads((logged_run / "config.json").read_text())
    assert LogSettings.from_record(record) == LogSettings(("tensorboard",), per_seed=True)


def test_a_fresh_run_into_an_old_log_replaces_its_curves(tmp_path, logged_run):
    """--overwrite with other seeds: TensorBoard shows the new run only, each step once."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(logged_run, out)
    run = RunConfig(**(SMALL | {"seed": 7}))
    log = LogSettings(("tensorboard",))
    train(run, build_config("a2c"), out, progress=False, overwrite=True, log=log)
    assert_logged_once_as_in_curves(out)


def test_ctrl_c_then_resume_logs_each_iteration_once(tmp_path, ctrl_c_after_first_checkpoint):
    pytest.importorskip("tensorboardX")
    out = tmp_path / "run"
    log = LogSettings(("tensorboard",))
    ctrl_c_after_first_checkpoint(
        lambda: train(RunConfig(**SMALL), build_config("a2c"), out, progress=False, log=log), out
    )
    assert not (out / "summary.json").exists()
    resume(out, progress=False)  # logs on: config.json names the logging
    assert_logged_once_as_in_curves(out)


def test_wandb_offline_run_leaves_its_offline_run_directory(tmp_path, monkeypatch, logged_run):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_CONSOLE", "off")  # leave pytest's capture of stdout alone
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "run"
    train(RunConfig(**SMALL), build_config("a2c"), out, progress=False, log=LogSettings(("wandb",)))
    runs = list((out / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    (data,) = runs[0].glob("run-*.wandb")
    assert data.stat().st_size > 0
    assert (out / "summary.json").exists()


def test_iteration_scalars_are_means_and_quartiles_over_the_seeds_that_ran():
    rows = {
        "seed": np.array([0, 1, 2, 0, 1]),
        "iteration": np.array([1, 1, 1, 2, 2]),  # seed 2 stopped after iteration 1
        "return_mean": np.array([10.0, 20.0, 30.0, 40.0, 60.0]),
        "return_max": np.array([10.0, 20.0, 30.0, 40.0, 60.0]),
        "train_episodes": np.array([1, 1, 1, 2, 2]),
        "train_steps": np.array([10, 20, 30, 50, 80]),
        "eval_return_mean": np.array([np.nan, np.nan, 5.0, 7.0, 9.0]),
        "confirm_return_mean": np.full(5, np.nan),
        "iteration_steps": np.array([10, 20, 30, 40, 60]),
        "losses/policy": np.array([1.0, 2.0, 3.0, 4.0, 5.0]),
    }
    scalars = iteration_scalars(rows, per_seed=True)
    first, second = scalars[1], scalars[2]
    assert first["charts/return_mean"] == 20.0
    assert (first["charts/return_mean_q25"], first["charts/return_mean_q75"]) == (15.0, 25.0)
    assert second["charts/return_mean"] == 50.0 and second["charts/seeds_training"] == 2
    assert first["eval/return_mean"] == 5.0 and second["eval/return_mean"] == 8.0
    assert first["losses/policy"] == 2.0 and second["charts/train_steps"] == 65.0
    assert "charts/train_steps_q25" not in first  # counts: mean only
    assert not any(tag.startswith("eval/confirm") for tag in first | second)  # none asked for
    assert second["seed_1/charts/return_mean"] == 60.0 and "seed_2/charts/return_mean" not in second
    assert "seed_0/eval/return_mean" not in first  # seed 0 was not evaluated at iteration 1


def test_row_quantiles_equal_numpys_nanquantile():
    values = np.random.default_rng(0).normal(size=(40, 9))
    values[np.random.default_rng(1).random(values.shape) < 0.4] = np.nan
    values[:, 0] = 1.0  # every row has a value, as where the logger asks
    values[3, 1:] = np.nan
    q25, q75 = _row_quantiles(values, (0.25, 0.75))
    np.testing.assert_allclose([q25, q75], np.nanquantile(values, [0.25, 0.75], axis=1))


def test_curves_file_written_chunk_by_chunk_equals_one_full_write():
    history, curves = History(), CurvesFile()
    rows = [
        {"seed": s, "iteration": i, "train_episodes": i, "return_mean": s + i / 3}
        for i in (1, 2, 3)
        for s in (5, 0)
    ]
    for end in (2, 4, 6):  # chunks of the run, seeds interleaved as the runner appends them
        history.columns = History.from_rows(rows[:end]).columns
        assert curves.text(history) == curves_csv(history)
    assert curves.text(history).splitlines()[1].startswith("0,1,1,")  # sorted by seed


@pytest.mark.parametrize(
    "args, message",
    [
        (["--log", "mlflow"], "--log 'mlflow' is not allowed; expected tensorboard, wandb"),
        (["--log-per-seed"], "--log-per-seed needs --log"),
    ],
)
def test_bad_log_flags_exit_2_with_one_line(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "a2c", "--out", str(tmp_path / "run"), "--quiet", *args])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "run").exists()


def test_logging_needs_a_run_directory():
    with pytest.raises(EvoacError, match="--log writes into the run directory"):
        train(RunConfig(**SMALL), log=LogSettings(("tensorboard",)))


def test_sigkill_after_the_first_checkpoint_leaves_readable_curves_and_partial_summary(tmp_path):
    out = tmp_path / "run"
    command = [sys.executable, "-m", "evoac.cli", "train", "a2c", *SMALL_FLAGS, "--quiet"]
    proc = subprocess.Popen([*command, "--out", str(out)])
    deadline = time.monotonic() + 300
    while proc.poll() is None and not (out / PARTIAL_SUMMARY_FILE).exists():
        assert time.monotonic() < deadline, "the run never wrote its first checkpoint"
        time.sleep(0.005)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    partial = json.loads((out / PARTIAL_SUMMARY_FILE).read_text())
    rows = read_curves(out)  # written before summary.partial.json: as far or further
    assert not (out / "summary.json").exists()
    assert partial["partial"] is True and 1 <= partial["blocks_done"] < partial["total_blocks"]
    assert partial["seeds_training"] == 2
    for seed in partial["per_seed"]:
        assert seed["status"] == "training"
        seed_rows = [r for r in rows if int(r["seed"]) == seed["seed"]]
        assert len(seed_rows) >= seed["iterations"] >= 20
        assert [int(r["iteration"]) for r in seed_rows] == list(range(1, len(seed_rows) + 1))

    final = resume(out, progress=False)
    assert "partial" not in final and not (out / PARTIAL_SUMMARY_FILE).exists()
    assert len(read_curves(out)) == 2 * 120
