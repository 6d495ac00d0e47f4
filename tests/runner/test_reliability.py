"""Trustworthy runs: kill and resume, validation, divergence, resume determinism.

Everything here trains for real (gymnax envs, the compiled runner, real files); the kill test
runs `evoac train` in subprocesses and stops them with SIGKILL.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from evoac import cli
from evoac.algorithms.registry import ALGORITHMS, build_config
from evoac.config import from_dict, validate
from evoac.envs import make_env
from evoac.errors import EvoacError
from evoac.runner import (
    CHECKPOINT_FILE,
    RunConfig,
    Trainer,
    inspect_run,
    make_progress,
    resume,
    run_trainer,
    train,
)

# 2 seeds, 8 evaluation blocks, one block per chunk: 8 checkpoints to kill between.
SMALL = [
    "--seeds", "2", "--max-episodes", "160", "--eval-every", "20", "--eval-episodes", "5",
    "--no-early-stop", "--chunk-blocks", "1", "--quiet",
]  # fmt: skip


def evoac_cmd(*args: object) -> list[str]:
    return [sys.executable, "-m", "evoac.cli", *map(str, args)]


def evoac_cmd_taking_ctrl_c(*args: object) -> list[str]:
    """`evoac_cmd` for a process that must take a Ctrl-C even when the tests run as a
    background job (`pytest ... &`), whose children start with SIGINT ignored."""
    start = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from evoac.cli import main; main(sys.argv[1:])"
    )
    return [sys.executable, "-c", start, *map(str, args)]


def run_cli(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run(evoac_cmd(*args), capture_output=True, text=True, timeout=600)


def results(run_dir: Path) -> dict:
    """What must not depend on interruptions: per-seed results, curves, final parameters."""
    summary = json.loads((run_dir / "summary.json").read_text())
    return {
        "per_seed": summary["per_seed"],
        "aggregate": summary["aggregate"],
        "curves": (run_dir / "curves.csv").read_text(),
        "params": (run_dir / "policy_params.msgpack").read_bytes(),
    }


def snapshot(directory: Path) -> dict[str, tuple[bytes, int]]:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(directory.iterdir())}


def wait_for(proc: subprocess.Popen, condition, timeout: float = 300.0) -> bool:
    """Poll until `condition()` holds; False if `proc` exited first."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and not condition():
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("the training subprocess never reached the kill point")
        time.sleep(0.005)
    return proc.poll() is None


def kill_when(proc: subprocess.Popen, condition) -> bool:
    """SIGKILL `proc` as soon as `condition()` holds; False if it exited first."""
    if not wait_for(proc, condition):
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return True


def checkpoint_inode(run_dir: Path) -> int | None:
    try:
        return (run_dir / CHECKPOINT_FILE).stat().st_ino  # a new inode per atomic replace
    except FileNotFoundError:
        return None


def small_cli_run() -> tuple[RunConfig, object]:
    """The settings `SMALL` gives on the command line."""
    run = RunConfig(
        algo="a2c", num_seeds=2, max_episodes=160, eval_every=20, eval_episodes=5,
        early_stop=False, chunk_blocks=1,
    )  # fmt: skip
    return run, build_config("a2c")


def test_sigkill_at_any_point_then_resume_gives_the_uninterrupted_results(tmp_path, capsys):
    ref, run = tmp_path / "ref", tmp_path / "run"
    train(*small_cli_run(), out=ref, progress=False)  # in-process: the API and CLI agree too

    # Kill point 1: config.json written, still compiling: no checkpoint yet. Meanwhile the
    # directory is locked: a second process may not resume it.
    proc = subprocess.Popen(evoac_cmd("train", "a2c", *SMALL, "--out", run))
    assert wait_for(proc, lambda: (run / "config.json").exists())
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "--resume", str(run), "--quiet"])
    assert exit_info.value.code == 2
    assert "in use by another evoac process" in capsys.readouterr().err
    assert kill_when(proc, lambda: True)
    resumed_from = [inspect_run(run).next_block]

    # Kill point 2: Ctrl-C right after the first checkpoint of the resumed run.
    proc = subprocess.Popen(
        evoac_cmd_taking_ctrl_c("train", "--resume", run, "--quiet"),
        stderr=subprocess.PIPE,
        text=True,
    )
    assert wait_for(proc, lambda: checkpoint_inode(run) is not None)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130
    assert err.strip().splitlines()[-1] == (
        f"interrupted; continue training with evoac train --resume {run}"
    )
    resumed_from.append(inspect_run(run).next_block)

    # Kill point 3: SIGKILL once a later checkpoint replaced that one.
    first = checkpoint_inode(run)
    proc = subprocess.Popen(evoac_cmd("train", "--resume", run, "--quiet"))
    assert kill_when(proc, lambda: checkpoint_inode(run) not in (None, first))
    resumed_from.append(inspect_run(run).next_block)
    assert not (run / "summary.json").exists()
    assert resumed_from[1] is not None and resumed_from[2] > resumed_from[1]
    assert resumed_from[2] < inspect_run(run).total_blocks

    # A kill inside an atomic write leaves a temporary file; resuming ignores and removes it.
    stale = run / f".{CHECKPOINT_FILE}.abc123.tmp"
    stale.write_bytes(b"half a checkpoint")
    cli.main(["train", "--resume", str(run), "--quiet"])
    assert "from its checkpoint" in capsys.readouterr().out
    assert not stale.exists()
    assert results(run) == results(ref)
    assert json.loads((run / "summary.json").read_text())["resumes"] == 3

    # A finished run resumed does nothing and says so.
    before = snapshot(run)
    cli.main(["train", "--resume", str(run)])
    assert "already finished; nothing to do" in capsys.readouterr().out
    assert snapshot(run) == before

    # Kill point 4: after the last checkpoint, before the results files were all written.
    (run / "summary.json").unlink()
    (run / "curves.csv").unlink()
    cli.main(["train", "--resume", str(run), "--quiet"])
    assert results(run) == results(ref)


def small_run(algo: str, seeds: int = 2, blocks: int = 4) -> tuple[RunConfig, object]:
    """`blocks` evaluation blocks (one chunk and checkpoint each) of at least 10 episodes."""
    config = build_config(algo)
    env, env_params, spec = make_env("CartPole-v0")
    algorithm = ALGORITHMS[algo].build(config, env, env_params, spec.horizon)
    per_iteration = algorithm.episodes_per_iteration
    block = -(-10 // per_iteration) * per_iteration
    run = RunConfig(
        algo=algo,
        num_seeds=seeds,
        max_episodes=blocks * block,
        eval_every=block,
        eval_episodes=3,
        early_stop=False,
        chunk_blocks=1,
    )
    return run, config


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_ctrl_c_then_resume_is_exact_for_every_algorithm(
    tmp_path, algo, ctrl_c_after_first_checkpoint
):
    run, config = small_run(algo, blocks=8)  # time after the first checkpoint to press Ctrl-C
    ref = train(run, config, out=tmp_path / "ref", progress=False)

    out = tmp_path / "run"
    ctrl_c_after_first_checkpoint(lambda: train(run, config, out=out, progress=False), out)
    assert not (out / "summary.json").exists()
    assert inspect_run(out).next_block < inspect_run(out).total_blocks

    summary = resume(out, progress=False)
    assert summary["per_seed"] == ref["per_seed"]
    assert results(out) == results(tmp_path / "ref")


def test_train_resume_flag_continues_or_returns_finished_runs(tmp_path):
    run, config = small_run("a2c", blocks=3)
    first = train(run, config, out=tmp_path / "run", progress=False)
    again = train(run, config, out=tmp_path / "run", progress=False, resume=True)
    assert again == first  # finished: the stored summary, nothing retrained
    other = RunConfig(**{**run.__dict__, "num_seeds": 3})
    with pytest.raises(EvoacError, match="other settings"):
        train(other, config, out=tmp_path / "run", progress=False, resume=True)


# ---- validation ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("finished") / "run"
    run, config = small_run("a2c", blocks=3)
    train(run, config, out=out, progress=False)
    return out


def corrupt_copies(finished: Path, root: Path) -> dict[str, Path]:
    """Run directories broken in the ways a disk, an editor or a user can break them."""
    dirs = {}

    def copy(name: str) -> Path:
        target = root / name
        shutil.copytree(finished, target)
        (target / "summary.json").unlink()
        dirs[name] = target
        return target

    (root / "empty").mkdir()
    dirs["empty"] = root / "empty"
    (root / "a-file").write_text("not a directory")
    dirs["a-file"] = root / "a-file"
    (copy("config-not-json") / "config.json").write_text("{not json")
    (copy("config-bad-value") / "config.json").write_text(
        (finished / "config.json").read_text().replace('"num_seeds": 2', '"num_seeds": 0')
    )
    (copy("config-unknown-algo") / "config.json").write_text(
        (finished / "config.json").read_text().replace('"algo": "a2c"', '"algo": "nope"')
    )
    (copy("config-unknown-field") / "config.json").write_text(
        (finished / "config.json").read_text().replace('"gamma"', '"gama"')
    )
    ckpt = copy("checkpoint-truncated") / CHECKPOINT_FILE
    ckpt.write_bytes(ckpt.read_bytes()[:300])
    (copy("checkpoint-garbage") / CHECKPOINT_FILE).write_bytes(b"\x00garbage\xff" * 10)
    edited = copy("checkpoint-other-config")
    (edited / "config.json").write_text(
        (finished / "config.json").read_text().replace('"gamma": 0.99', '"gamma": 0.9')
    )
    (copy("summary-corrupt") / "summary.json").write_text('{"per_seed": [')
    return dirs


BAD_TRAIN_ARGS = {
    "seeds 0": ["a2c", "--seeds", "0"],
    "negative seed": ["a2c", "--seed", "-1"],
    "seed overflow": ["a2c", "--seed", "4294967295", "--seeds", "2"],
    "budget 0": ["a2c", "--max-episodes", "0"],
    "budget below one iteration": ["es", "--max-episodes", "10"],
    "eval episodes 0": ["a2c", "--eval-episodes", "0"],
    "eval every 0": ["a2c", "--eval-every", "0"],
    "chunk blocks -1": ["a2c", "--chunk-blocks", "-1"],
    "seeds not an int": ["a2c", "--seeds", "abc"],
    "population 1": ["es", "--set", "population_size=1"],
    "population not an int": ["es", "--set", "population_size=2.5"],
    "std 0": ["es", "--set", "noise_std=0"],
    "std negative": ["es-best", "--set", "noise_std=-0.1"],
    "std nan": ["es", "--set", "noise_std=nan"],
    "lr inf": ["es", "--set", "learning_rate=inf"],
    "es lr 0": ["es", "--set", "learning_rate=0"],
    "actor lr 0": ["a2c", "--set", "actor_lr=0"],
    "critic lr negative": ["a2c", "--set", "critic_lr=-1"],
    "episodes per update 0": ["a2c", "--set", "episodes_per_update=0"],
    "gamma above 1": ["a2c", "--set", "gamma=1.5"],
    "hidden size 0": ["a2c", "--set", "actor_hidden=0"],
    "bad bool": ["a2c", "--set", "normalize_advantages=maybe"],
    "unknown activation": ["a2c", "--set", "activation=sigmoid"],
    "unknown field": ["a2c", "--set", "nosuchfield=1"],
    "set without =": ["a2c", "--set", "gamma"],
    "unknown strategy": ["es", "--set", "strategy=nosuch"],
    "unknown selection": ["es", "--set", "selection=worst"],
    "unknown algorithm": ["nosuchalgo"],
    "unknown env": ["a2c", "--env", "Pong-v0"],
    "unknown preset": ["a2c", "--preset", "nosuch"],
    "no algorithm": [],
    "unknown option": ["a2c", "--nosuch"],
}


def run_main(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


@pytest.mark.parametrize("args", list(BAD_TRAIN_ARGS.values()), ids=list(BAD_TRAIN_ARGS))
def test_bad_train_arguments_exit_2_with_one_line(tmp_path, capsys, args):
    out = tmp_path / "out"
    code, _, err = run_main(["train", *args, "--out", str(out), "--quiet"], capsys)
    assert_one_line_error(code, err)
    assert not out.exists()  # nothing was created or written


def test_out_dir_problems_exit_2_and_touch_nothing(tmp_path, capsys, finished_run):
    before = snapshot(finished_run)
    code, _, err = run_main(["train", "a2c", "--out", str(finished_run)], capsys)
    assert_one_line_error(code, err, str(finished_run), "--overwrite", "--resume")
    assert snapshot(finished_run) == before

    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for out in (a_file, a_file / "sub", Path("/proc/evoac-unwritable")):
        code, _, err = run_main(["train", "a2c", "--out", str(out)], capsys)
        assert_one_line_error(code, err, str(out))
    assert a_file.read_text() == "x"

    not_a_run = tmp_path / "not-a-run"
    not_a_run.mkdir()
    (not_a_run / "notes.txt").write_text("mine")
    for extra in ([], ["--overwrite"]):  # --overwrite replaces a run's files, nothing else
        code, _, err = run_main(["train", "a2c", "--out", str(not_a_run), *extra], capsys)
        assert_one_line_error(code, err, str(not_a_run), "holds no evoac run", "'notes.txt'")
        assert [p.name for p in not_a_run.iterdir()] == ["notes.txt"]

    code, _, err = run_main(
        ["train", "a2c", "--seeds", "0", "--out", str(finished_run), "--overwrite"], capsys
    )
    assert_one_line_error(code, err, "--seeds=0")
    assert snapshot(finished_run) == before  # --overwrite only after everything validated


def test_overwrite_replaces_the_run(tmp_path, capsys, finished_run):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    (out / "notes.txt").write_text("mine")
    (out / "eval.json").write_text("{}")
    argv = ["train", "a2c", "--seeds", "2", "--max-episodes", "30", "--eval-every", "10"]
    argv += ["--eval-episodes", "3", "--no-early-stop", "--chunk-blocks", "1"]
    cli.main([*argv, "--out", str(out), "--overwrite", "--quiet"])
    assert json.loads((out / "summary.json").read_text())["resumes"] == 0
    assert results(out) == results(finished_run)  # same settings, same results
    assert not (out / "eval.json").exists()  # the old run's files are gone...
    assert (out / "notes.txt").read_text() == "mine"  # ...and only those


def test_bad_resume_dirs_exit_2_and_touch_nothing(tmp_path, capsys, finished_run):
    dirs = corrupt_copies(finished_run, tmp_path)
    dirs["missing"] = tmp_path / "missing"
    for name, run_dir in dirs.items():
        before = snapshot(run_dir) if run_dir.is_dir() else None
        code, _, err = run_main(["train", "--resume", str(run_dir), "--quiet"], capsys)
        assert_one_line_error(code, err, str(run_dir))
        if before is not None:
            assert snapshot(run_dir) == before, name
    code, _, err = run_main(["train", "a2c", "--resume", str(finished_run)], capsys)
    assert_one_line_error(code, err, "drop ALGO")
    code, _, err = run_main(["train", "--resume", str(finished_run), "--seeds", "3"], capsys)
    assert_one_line_error(code, err, "drop --seeds")


def test_errors_from_the_installed_command_have_no_traceback(tmp_path):
    done = run_cli("train", "--resume", tmp_path / "none")
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("error: ")


def test_python_api_checks_types_and_ranges():
    with pytest.raises(EvoacError, match="num_seeds='3' is not a valid int"):
        validate(RunConfig(num_seeds="3"))
    with pytest.raises(EvoacError, match="num_seeds=True is not a valid int"):
        validate(RunConfig(num_seeds=True))
    with pytest.raises(EvoacError, match="actor_hidden"):
        validate(build_config("a2c").__class__(actor_hidden=(32, "x")))
    with pytest.raises(EvoacError, match="population_size=1"):
        Trainer(RunConfig(algo="es"), build_config("es", overrides={"population_size": "1"}))
    with pytest.raises(EvoacError, match="unknown field 'speed'"):
        from_dict(RunConfig, {"speed": 1})
    assert from_dict(RunConfig, {"seed": 3}) == RunConfig(seed=3)


# ---- divergence ------------------------------------------------------------------------


def test_absurd_learning_rate_diverges_and_is_reported(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "a2c", "--seeds", "2", "--max-episodes", "40", "--eval-every", "10"]
    cli.main([*argv, "--eval-episodes", "2", "--set", "actor_lr=1e30", "--out", str(out)])
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["aggregate"]["diverged"] == 2
    for seed in summary["per_seed"]:
        assert seed["status"] == "diverged"
        assert 1 <= seed["diverged_iteration"] <= seed["iterations"] < 40
        assert seed["train_episodes"] == seed["iterations"]  # frozen: no more episodes spent
    assert "diverged: 2 of 2 seeds" in printed
    # The diverging iteration is the last row of each seed in curves.csv.
    rows = (out / "curves.csv").read_text().splitlines()[1:]
    last = {int(r.split(",")[0]): int(r.split(",")[1]) for r in rows}
    assert last == {s["seed"]: s["diverged_iteration"] for s in summary["per_seed"]}


class PoisonedTrainer(Trainer):
    """Seed 1 starts from actor parameters so large that its first update overflows."""

    def init_carry(self, seed):
        carry = super().init_carry(seed)
        scale = jnp.where(seed == 1, jnp.float32(1e30), jnp.float32(1.0))
        state = carry.algo_state
        state = state.replace(actor_params=jax.tree.map(lambda p: p * scale, state.actor_params))
        return carry.replace(algo_state=state)


def test_a_diverging_seed_is_frozen_and_the_others_train_on(tmp_path):
    run, config = small_run("a2c", seeds=3, blocks=3)
    bar = make_progress()  # not started: it only collects the stats text
    poisoned = run_trainer(PoisonedTrainer(run, config), tmp_path / "poisoned", progress=bar)
    clean = train(run, config, progress=False)
    by_seed = {s["seed"]: s for s in poisoned["per_seed"]}
    assert by_seed[1]["status"] == "diverged" and by_seed[1]["diverged_iteration"] == 1
    assert by_seed[1]["train_episodes"] == 1
    assert poisoned["aggregate"]["diverged"] == 1
    assert "diverged 1" in bar.tasks[0].fields["stats"]
    for seed in (0, 2):  # untouched by their neighbour, down to the last number
        assert by_seed[seed] == clean["per_seed"][seed]
        assert by_seed[seed]["status"] != "diverged"
    curves = (tmp_path / "poisoned" / "curves.csv").read_text().splitlines()
    assert sum(r.startswith("1,") for r in curves[1:]) == 1


def test_no_checkpoint_or_results_without_out():
    run, config = small_run("a2c", blocks=3)
    cwd_before = set(os.listdir("."))
    train(run, config, progress=False)
    assert set(os.listdir(".")) == cwd_before
