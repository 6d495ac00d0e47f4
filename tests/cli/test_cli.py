"""The real CLI in subprocesses: results files of `train`, one-line errors, `list`, `--help`.

Each subprocess pays seconds for importing JAX and gymnax, so the commands run concurrently in
one module fixture, and the bad inputs run twice over: a few as their own `evoac` process (exit
status of a real process), and all of them through `evoac.cli.main`, the console script's entry
point, in this process while those run.
"""

import contextlib
import csv
import dataclasses
import io
import json
import subprocess
import sys
import traceback
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import typer
from flax import serialization
from typer.testing import CliRunner

import evoac.cli
import evoac.config
import evoac.runner
from evoac.algorithms.a2c import A2CConfig
from evoac.algorithms.es import ESConfig
from evoac.algorithms.registry import ALGORITHMS, build_config
from evoac.envs import ENV_SPECS
from evoac.runner import RunConfig

EVOAC = [sys.executable, "-m", "evoac.cli"]
SCRIPT = str(Path(sys.executable).parent / "evoac")
MAX_PARALLEL = 2  # each process spends seconds importing JAX; more only thrashes 2 cores

# name -> (arguments after `train`, substrings the error line must contain)
BAD_INPUTS = {
    "unknown-algorithm": (["nope"], ["'nope'", "a2c", "es-best"]),
    "unknown-env": (["a2c", "--env", "Pong-v9"], ["'Pong-v9'", "CartPole-v0", "Acrobot-v1"]),
    "unknown-field": (["a2c", "--set", "gama=0.9"], ["--set gama=0.9", "gamma"]),
    "zero-seeds": (["a2c", "--seeds", "0"], ["--seeds=0 is out of range; expected >= 1"]),
    "zero-max-episodes": (
        ["a2c", "--max-episodes", "0"],
        ["--max-episodes=0 and --max-steps=0", ">= 1"],
    ),
    "seeds-not-int": (["a2c", "--seeds", "x"], ["--seeds=x", "10 or 0,5,9"]),
    "negative-seed-in-list": (["a2c", "--seeds", "0,-5"], ["--seeds=0,-5 holds -5", ">= 0"]),
    "repeated-seed": (["a2c", "--seeds", "3,1,3"], ["--seeds=3,1,3", "seed 3 more than once"]),
    "seed-and-list": (["a2c", "--seed", "2", "--seeds", "0,1"], ["--seed=2", "list of --seeds"]),
    "gamma-not-float": (["a2c", "--set", "gamma=abc"], ["--set gamma=abc", "float"]),
    "gamma-above-1": (["a2c", "--set", "gamma=1.5"], ["--set gamma=1.5 is out of range"]),
    "bad-choice": (
        ["a2c", "--set", "activation=elu"],
        ["--set activation=elu", "one of relu, tanh"],
    ),
    "seed-group-not-dividing": (
        ["a2c", "--seeds", "4", "--seed-group", "3"],
        ["--seed-group=3", "the 2 seeds of a device"],
    ),
    "negative-seed-group": (["a2c", "--seed-group", "-1"], ["--seed-group=-1", ">= 0"]),
    "negative-max-episodes": (["a2c", "--max-episodes", "-1"], ["--max-episodes=-1", ">= 0"]),
    "devices-not-int": (["a2c", "--devices", "x"], ["--devices=x is not a valid integer"]),
    "too-many-devices": (["a2c", "--devices", "64"], ["--devices=64", "at most 2"]),
    "zero-eval-episodes": (["a2c", "--eval-episodes=0"], ["--eval-episodes=0", ">= 1"]),
    "minibatches-not-dividing": (
        ["ppo", "--set", "num_minibatches=5"],
        ["--set num_minibatches=5", "--set num_envs x --set num_steps", "divisor of 512"],
    ),
    "steps-below-one-rollout": (
        ["ppo", "--env", "Pendulum-v1", "--max-steps", "100"],
        ["--max-steps=100", "below one iteration of ppo", "at least 2048"],
    ),
    "sde-on-discrete": (
        ["ppo", "--set", "use_sde=true"],
        ["--set use_sde=True", "applies only to continuous action spaces"],
    ),
    "malformed-schedule": (
        ["ppo", "--set", "anneal_clip=lin_abc"],
        ["--set anneal_clip", "lin_abc"],
    ),
    "rmsprop-without-rmsprop": (
        ["a2c", "--set", "rmsprop_alpha=0.9"],
        ["--set rmsprop_alpha=0.9", "applies only to --set optimizer=rmsprop"],
    ),
    "rmsprop-on-ppo": (["ppo", "--set", "rmsprop_eps=0.1"], ["--set rmsprop_eps", "not a field"]),
    "two-initialisations": (
        ["ars", "--env", "Pendulum-v1", "--preset", "rlzoo", "--set", "zero_init=true"],
        ["--set torch_init=True", "--set zero_init=true both set the actor's start"],
    ),
    "rlzoo-elsewhere": (
        ["ppo", "--env", "brax/hopper", "--preset", "rlzoo"],
        ["--preset rlzoo of ppo has no settings for env 'brax/hopper'", "MountainCar-v0"],
    ),
}
NO_FIELD_NAMES = ("num_seeds", "seed_ids", "max_episodes", "seed_group", "eval_episodes", "(")
"""What no error line of `evoac train` shows: internal field names, Python tuples."""

# bad inputs that also run as a process of their own (argument parser, EvoacError, file system)
OWN_PROCESS = ("unknown-algorithm", "seeds-not-int", "unwritable-out")


def run_main(argv: list[str]) -> tuple[int, str, str]:
    """`evoac.cli.main(argv)` in this process: (exit status, stdout, stderr)."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            evoac.cli.main(argv)
        except SystemExit as exit:
            code = exit.code if isinstance(exit.code, int) else int(exit.code is not None)
        except BaseException:
            traceback.print_exc()
            code = 1
    return code, out.getvalue(), err.getvalue()


# the columns issue 2 lists for curves.csv
CURVE_COLUMNS = (
    "seed", "iteration", "train_episodes", "train_steps", "return_mean", "return_max",
    "eval_return_mean", "confirm_return_mean",
)  # fmt: skip

TRAIN_ARGS = [
    "train", "es", "--seed", "5", "--seeds", "2", "--max-episodes", "120",
    "--eval-every", "50", "--eval-episodes", "5",
    "--set", "population_size=20", "--set", "noise_std=0.05", "--quiet",
]  # fmt: skip


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    """Run every command of this module concurrently; name -> (returncode, stdout, stderr)."""
    tmp = tmp_path_factory.mktemp("cli")
    blocker = tmp / "a-regular-file"
    blocker.write_text("not a directory")
    bad = {
        name: ["train", *args, "--out", str(tmp / name)] for name, (args, _) in BAD_INPUTS.items()
    }
    bad["unwritable-out"] = ["train", "a2c", "--out", str(blocker / "run")]
    commands = {
        "train": EVOAC + TRAIN_ARGS + ["--out", str(tmp / "run")],
        "list": [SCRIPT, "list"],
        "help": EVOAC + ["train", "--help"],
        "own-unknown-algorithm": [SCRIPT, *bad["unknown-algorithm"]],
        "own-seeds-not-int": EVOAC + bad["seeds-not-int"],
        "own-unwritable-out": EVOAC + bad["unwritable-out"],
    }

    def execute(cmd):
        proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=300)
        return proc.returncode, proc.stdout, proc.stderr

    with ThreadPoolExecutor(MAX_PARALLEL) as pool:  # `train` first: it is the longest
        running = pool.map(execute, commands.values())
        with pytest.MonkeyPatch.context() as patch:  # meanwhile every bad input through main
            patch.chdir(tmp)
            in_process = {name: run_main(argv) for name, argv in bad.items()}
        results = dict(zip(commands, running, strict=True))
    results |= in_process
    results["tmp"] = tmp
    return results


@pytest.fixture(scope="module")
def run_dir(cli):
    code, stdout, stderr = cli["train"]
    assert code == 0, stderr
    return cli["tmp"] / "run"


def test_train_writes_every_results_file_atomically(run_dir, cli):
    names = {p.name for p in run_dir.iterdir()}
    assert {"config.json", "summary.json", "curves.csv", "policy_params.msgpack"} <= names
    assert not [n for n in names if n.endswith(".tmp")], "temporary files left behind"
    assert str(run_dir) in cli["train"][1]


def test_summary_has_every_listed_key(run_dir):
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in (
        "algo", "env", "seeds", "threshold", "solve_score", "per_seed", "aggregate",
        "wall_time_s", "compile_time_s", "train_steps_total", "steps_per_s",
    ):  # fmt: skip
        assert key in summary, key
    assert (summary["algo"], summary["env"], summary["seeds"]) == ("es", "CartPole-v0", [5, 6])
    assert (summary["threshold"], summary["solve_score"]) == (200, 195)
    assert [p["seed"] for p in summary["per_seed"]] == [5, 6]
    for entry in summary["per_seed"]:
        for key in (
            "seed", "first_hit_episodes", "solved_episodes", "final_eval_return",
            "train_episodes", "train_steps", "status",
        ):  # fmt: skip
            assert key in entry, key
        assert entry["train_episodes"] == 120  # population 20 from --set, 6 generations
        assert entry["status"] in {"solved", "budget", "diverged"}
    aggregate = summary["aggregate"]
    for name in ("first_hit_episodes", "solved_episodes"):
        assert {"mean", "median", "iqm", "ci95"} <= set(aggregate[name])
        assert len(aggregate[name]["ci95"]) == 2
    assert 0.0 <= aggregate["first_hit_rate"] <= 1.0
    assert 0.0 <= aggregate["solved_rate"] <= 1.0
    assert summary["train_steps_total"] == sum(p["train_steps"] for p in summary["per_seed"])


def test_curves_csv_has_the_listed_columns(run_dir):
    with open(run_dir / "curves.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        rows = list(reader)
    listed = [c for c in reader.fieldnames if c in CURVE_COLUMNS]
    assert listed == list(CURVE_COLUMNS)  # extra columns (ES: generation) may sit between
    assert len(rows) == 2 * 6
    assert {r["seed"] for r in rows} == {"5", "6"}
    assert any(r["eval_return_mean"] == "" for r in rows)
    assert any(r["eval_return_mean"] != "" for r in rows)


def test_config_json_is_enough_to_rerun(run_dir):
    record = json.loads((run_dir / "config.json").read_text())
    assert record["run"]["algo"] == "es"
    assert (record["run"]["seed"], record["run"]["num_seeds"]) == (5, 2)
    assert record["run"]["max_episodes"] == 120
    assert {"evoac", "jax", "gymnax"} <= set(record["versions"])
    fields = {f.name for f in dataclasses.fields(ESConfig)}
    assert set(record["algo_config"]) == fields
    restored = ESConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in record["algo_config"].items()}
    )
    expected = build_config("es", "paper", {"population_size": "20", "noise_std": "0.05"})
    assert restored == expected


def test_policy_params_hold_every_seed(run_dir):
    params = serialization.msgpack_restore((run_dir / "policy_params.msgpack").read_bytes())
    leaves = [np.asarray(x) for x in _leaves(params)]
    assert leaves and all(leaf.shape[0] == 2 for leaf in leaves)
    assert all(np.isfinite(leaf).all() for leaf in leaves)


def _leaves(tree):
    if isinstance(tree, dict):
        for value in tree.values():
            yield from _leaves(value)
    else:
        yield tree


def check_bad_input(cli, name, result):
    code, stdout, stderr = result
    assert code == 2, (stdout, stderr)
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    expected = BAD_INPUTS[name][1] if name in BAD_INPUTS else ["a-regular-file", "not writable"]
    for text in expected:
        assert text in lines[0], (text, lines[0])
    if name in BAD_INPUTS and name not in ("unknown-field", "too-many-devices", "sde-on-discrete"):
        assert not any(text in lines[0] for text in NO_FIELD_NAMES), lines[0]
    if name != "unwritable-out":
        assert not (cli["tmp"] / name).exists(), "a bad run must not create its --out"


@pytest.mark.parametrize("name", [*BAD_INPUTS, "unwritable-out"])
def test_bad_input_exits_2_with_one_line(cli, name):
    check_bad_input(cli, name, cli[name])


@pytest.mark.parametrize("name", OWN_PROCESS)
def test_bad_input_process_exits_2_with_one_line(cli, name):
    check_bad_input(cli, name, cli[f"own-{name}"])


def test_list_mentions_every_algorithm_env_and_preset(cli):
    code, stdout, stderr = cli["list"]
    assert code == 0, stderr
    for name in ALGORITHMS:
        assert name in stdout
    for env_id in ENV_SPECS:
        assert env_id in stdout
    assert "--preset paper" in stdout
    # Which preset a run naming none gets (the zoo's off the paper's envs).
    assert "acrobot on Acrobot-v1" in stdout.split("default presets")[1].split("strategies")[0]


def test_train_help_lists_options_and_config_fields(cli):
    code, stdout, stderr = cli["help"]
    assert code == 0, stderr
    for option in ("--env", "--seed", "--seeds", "--max-episodes", "--preset", "--out", "--set"):
        assert option in stdout
    for config_cls in (A2CConfig, ESConfig):
        for field in dataclasses.fields(config_cls):
            assert field.name in stdout, field.name
    assert "discount factor" in stdout  # field docs become the help text


def squeeze(text: str) -> str:
    return "".join(text.split())  # --help wraps lines anywhere


def test_train_help_has_an_option_per_run_config_field_with_its_help(cli):
    stdout = cli["help"][1]
    for field in dataclasses.fields(RunConfig):
        if field.name in evoac.cli.NO_OPTION:
            continue
        flag = evoac.cli.flag_name(RunConfig, field.name)
        if field.type in (bool, "bool"):
            flag = f"{flag} / --no-{flag[2:]}"
        assert flag in stdout, flag
        assert squeeze(field.metadata["help"]) in squeeze(stdout), field.name


def test_train_help_lists_the_choices_of_every_config_field(cli):
    stdout = squeeze(cli["help"][1])
    assert "activation[relu|tanh]" in stdout
    for entry in ALGORITHMS.values():
        for field in dataclasses.fields(entry.config_cls):
            if field.metadata.get("choices"):
                listed = f"{field.name}[{'|'.join(map(str, field.metadata['choices']))}]"
                assert listed in stdout, listed


@dataclasses.dataclass(frozen=True)
class RunConfigWithChoice(RunConfig):
    backend: str = evoac.config.option(
        "gymnax", "where the episodes run", choices=("gymnax", "gymnasium")
    )


def test_a_run_config_choice_field_becomes_an_option_with_its_choices(monkeypatch):
    monkeypatch.setattr(evoac.runner, "RunConfig", RunConfigWithChoice)
    app = typer.Typer(rich_markup_mode=None)
    app.command()(evoac.cli._with_run_options(evoac.cli.train))
    app.command("other")(evoac.cli.list_all)  # two commands: `train` is a subcommand
    help_text = CliRunner().invoke(app, ["train", "--help"]).output
    assert "--backend [gymnax|gymnasium]" in help_text
    assert "where the episodes run" in help_text
    argv = ["train", "a2c", "--backend", "brax"]
    with pytest.raises(evoac.config.FieldError) as err:
        app(args=argv, standalone_mode=False)
    assert err.value.named(evoac.cli.flag_name, str) == (
        "--backend=brax is not allowed; expected one of gymnax, gymnasium"
    )


def test_num_envs_sets_the_field_the_config_names():
    from evoac.api import configure

    for algo, overrides, field_name in (
        ("a2c", {}, "episodes_per_update"),
        ("a2c", {"mode": "nstep"}, "num_envs"),
        ("ppo", {}, "num_envs"),
        ("vanilla-eppo", {}, "num_envs"),
        ("eppo", {}, "num_envs"),
    ):
        _, config = configure(algo, {}, overrides)
        assert config.num_envs_field == field_name, algo
    _, config = configure("es", {}, {})
    assert not hasattr(config, "num_envs_field")
