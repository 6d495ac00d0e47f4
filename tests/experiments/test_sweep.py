"""evoac sweep: specs and their trials, the executors (serial, two local workers, a real local
Ray cluster with a worker killed mid-trial) giving the same per-seed results, resume, the
report, and bad input."""

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest

from evoac.cli import main
from evoac.errors import EvoacError
from evoac.experiments import sweep
from evoac.experiments.sweep.spec import check_spec, parse_values

# 4 configurations x 100 seeds, a tiny budget. One device per trial, so that a trial splits
# its seeds alike in this two-device process and in a one-core worker (the split changes
# results by float rounding only, but it does change them).
SPEC = {
    "algo": "a2c",
    "grid": {"actor_lr": [0.003, 0.01, 0.03, 0.1]},
    "seeds": 100,
    "max_episodes": 200,
    "eval_every": 10,
    "eval_episodes": 10,
    "devices": 1,
}


def per_seed(sweep_dir: Path) -> dict[str, list]:
    trials, _ = sweep.load_sweep(sweep_dir)
    return {
        t.name: json.loads((sweep.trial_dir(sweep_dir, t) / "summary.json").read_text())["per_seed"]
        for t in trials
    }


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweeps") / "serial"
    sweep.sweep(SPEC, out, echo=lambda _: None)
    return out


def test_serial_sweep_writes_a_run_per_trial_and_the_report(serial):
    record = json.loads((serial / "sweep.json").read_text())
    assert record["spec"]["grid"] == SPEC["grid"] and len(record["trials"]) == 4
    rows = (serial / "sweep.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) == 5 and "actor_lr" in header
    for column in (
        "solved_episodes_km_median",
        "first_hit_steps_km_ci95_hi",
        "solved_rate_ci95_lo",
    ):
        assert column in header
    best = (serial / "best.md").read_text()
    assert "ranked by solved_episodes" in best and best.count("| a2c (paper) actor_lr=") == 4
    assert {p.name for p in (serial / "figures").iterdir()} == {
        f"survival-CartPole-v0-{unit}.png" for unit in ("episodes", "iterations", "steps")
    }


def test_two_local_workers_give_the_serial_per_seed_results(serial, tmp_path):
    out = tmp_path / "local"
    sweep.sweep(SPEC, out, workers=2, echo=lambda _: None)
    assert per_seed(out) == per_seed(serial)
    devices = {
        json.loads((p / "summary.json").read_text())["devices"] for p in (out / "trials").iterdir()
    }
    assert devices == {1}  # a core, so a device, each


def test_a_batched_sweep_gives_the_serial_per_seed_results(serial, tmp_path):
    out = tmp_path / "batched"  # the four learning rates as one program
    sweep.sweep(SPEC | {"batch": True}, out, echo=lambda _: None)
    assert per_seed(out) == per_seed(serial)
    summaries = [json.loads((p / "summary.json").read_text()) for p in (out / "trials").iterdir()]
    assert all("batch" in summary for summary in summaries)


def lock_holder(run_dir: Path) -> int | None:
    """The process that holds `run_dir`'s run lock (an flock: /proc/locks), if any."""
    inode = os.stat(run_dir).st_ino
    for line in Path("/proc/locks").read_text().splitlines():
        fields = line.split()
        if "FLOCK" in fields and fields[5].endswith(f":{inode}"):
            return int(fields[4])
    return None


def test_ray_retries_a_killed_worker_and_the_trial_resumes_from_its_checkpoint(serial, tmp_path):
    ray = pytest.importorskip("ray")
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    out = tmp_path / "ray"
    failures = []

    def run():
        try:
            sweep.sweep(SPEC, out, executor="ray", echo=lambda _: None)
        except BaseException as err:  # seen by the test's thread
            failures.append(err)

    runner = threading.Thread(target=run)
    try:
        runner.start()
        killed = None
        while killed is None and runner.is_alive():
            for run_dir in sorted((out / "trials").glob("*")) if (out / "trials").is_dir() else []:
                if (run_dir / "checkpoint.msgpack").exists() and not (
                    run_dir / "summary.json"
                ).exists():
                    pid = lock_holder(run_dir)
                    if pid is not None and pid != os.getpid():
                        os.kill(pid, signal.SIGKILL)
                        killed = run_dir
                        break
            time.sleep(0.005)
        runner.join()
    finally:
        ray.shutdown()
    assert not failures, failures
    assert killed is not None, "every trial finished before a checkpoint could be killed"
    summary = json.loads((killed / "summary.json").read_text())
    assert summary["resumes"] >= 1  # the retry went on from the checkpoint
    assert per_seed(out) == per_seed(serial)


def test_a_killed_sweeps_local_workers_end_with_it(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "killed"
    argv = ["--algo", "a2c", "--seeds", "2", "--max-episodes", "100000", "--eval-every", "10"]
    argv += ["--grid", "actor_lr=0.01,0.03", "--workers", "2", "--out", str(out)]
    parent = subprocess.Popen([sys.executable, "-m", "evoac", "sweep", *argv])
    worker = None
    try:
        deadline = time.monotonic() + 120
        while worker is None and time.monotonic() < deadline and parent.poll() is None:
            for run_dir in (out / "trials").glob("*") if (out / "trials").is_dir() else []:
                worker = lock_holder(run_dir) or worker
            time.sleep(0.05)
        assert worker is not None and worker != parent.pid, "no worker started a trial"
        parent.terminate()  # only the sweep's own process, as `kill PID` sends it
        parent.wait(30)
        deadline = time.monotonic() + 10
        while Path(f"/proc/{worker}").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not Path(f"/proc/{worker}").exists(), "the worker trains on without its sweep"
    finally:
        parent.kill()
        if worker is not None and Path(f"/proc/{worker}").exists():
            os.kill(worker, signal.SIGKILL)  # a failed test leaves no orphan training


def test_resume_finishes_an_interrupted_sweep_and_a_finished_one_is_left_alone(serial, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(serial, out)
    last = sorted((out / "trials").iterdir())[-1]
    for name in ("summary.json", "policy_params.msgpack", "best.md", "sweep.csv"):
        (last / name).unlink(missing_ok=True)
        (out / name).unlink(missing_ok=True)
    said = []
    sweep.sweep_resume(out, echo=said.append)
    assert "1 of 4 trials to run" in said[0]
    assert per_seed(out) == per_seed(serial)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    said.clear()
    sweep.sweep(SPEC, out, echo=said.append)  # the same sweep again: nothing to do
    assert said == [f"{out}: the sweep is already finished; nothing to do"]
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before


def test_evoac_plot_redraws_a_sweep_directory(serial, tmp_path, capsys):
    main(["plot", str(serial), "--out", str(tmp_path / "plots")])
    assert (tmp_path / "plots" / "best.md").read_text() == (serial / "best.md").read_text()
    assert (tmp_path / "plots" / "figures" / "survival-CartPole-v0-steps.png").is_file()


def test_a_spec_file_of_studies_expands_to_each_algorithms_grid():
    spec = sweep.read_spec(Path(__file__).parents[2] / "scripts" / "sweeps" / "presets.toml")
    trials = sweep.expand(check_spec(spec))
    counts = {algo: sum(t.algo == algo for t in trials) for algo in spec_algos(spec)}
    assert counts == {"a2c": 12, "es": 12, "es-best": 12, "vanilla-ea2c": 8, "ea2c": 12}
    assert all(t.seeds == tuple(range(1000, 1016)) for t in trials)
    assert len({t.name for t in trials}) == len(trials)


def spec_algos(spec):
    return [study["algo"] for study in spec["study"]]


def test_yaml_spec_seed_blocks_and_sampled_points(tmp_path):
    path = tmp_path / "spec.yaml"
    path.write_text(
        "algo: a2c\nseeds: 10\nseed_block: 4\nmax_episodes: 50\nsample: 3\n"
        "ranges: {actor_lr: {low: 0.001, high: 0.1, log: true}}\n"
    )
    trials = sweep.expand(check_spec(sweep.read_spec(path)))
    assert [t.seeds for t in trials[:3]] == [(0, 1, 2, 3), (4, 5, 6, 7), (8, 9)]
    rates = [t.point["actor_lr"] for t in trials]
    assert len(trials) == 9 and len(set(rates)) == 3 and all(0.001 <= r <= 0.1 for r in rates)
    again = sweep.expand(check_spec(sweep.read_spec(path)))
    assert [t.point for t in again] == [t.point for t in trials]  # seeded: resumable


def test_grid_values_parse_as_json_else_as_names():
    assert parse_values("0.01,0.03") == [0.01, 0.03]
    assert parse_values("tanh,relu") == ["tanh", "relu"]
    assert parse_values("[32],[64,64]") == [[32], [64, 64]]
    assert parse_values("") == []


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--algo", "nope"], "unknown algorithm 'nope'"),
        (["--algo", "a2c", "--grid", "nope=1,2"], "nope=1 is not a field of A2CConfig"),
        (["--algo", "a2c", "--grid", "actor_lr="], "--grid actor_lr has no values"),
        (["--algo", "a2c", "--executor", "slurm"], "--executor 'slurm' is not allowed"),
        (["--algo", "a2c", "--rank-by", "speed"], "--rank-by 'speed' is not allowed"),
        (
            ["--algo", "a2c", "--executor", "ray", "--ray-address", "127.0.0.1:1"],
            "--ray-address 127.0.0.1:1 is unreachable",
        ),
        ([], "no algorithm; give algo"),
        (
            ["--algo", "a2c", "--grid", "episodes_per_update=1,2", "--batch"],
            "--batch: --grid episodes_per_update=(1, 2) is not batchable",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(args, message, tmp_path, capsys):
    out = tmp_path / "sweep"
    with pytest.raises(SystemExit) as exit_info:
        main(["sweep", *args, "--seeds", "2", "--max-episodes", "20", "--out", str(out)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and err.count("\n") == 1, err
    assert not out.exists()


def test_a_spec_with_an_unknown_key_or_an_empty_grid_is_refused(tmp_path, capsys):
    path = tmp_path / "spec.toml"
    path.write_text('algo = "a2c"\nlearning_rat = 0.1\n')
    with pytest.raises(SystemExit):
        main(["sweep", str(path), "--out", str(tmp_path / "out")])
    assert "unknown key 'learning_rat'" in capsys.readouterr().err
    with pytest.raises(EvoacError, match="grid field 'actor_lr' has no values"):
        check_spec({"algo": "a2c", "grid": {"actor_lr": []}})
    assert not (tmp_path / "out").exists()
