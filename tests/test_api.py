"""The Python API (`evoac.train`, `Run`, `load_run`) and a user's own JAX env (`register_env`,
`--env package.module:make`), on a small env defined here: a corridor of a few cells that
pays 1 at its far end.

The registry is swapped for a copy for this module, so the envs registered here stay out of
the other modules' view; every training run is tiny (a few iterations of two seeds).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from gymnax.environments import environment, spaces

import evoac
import evoac.cli
from evoac.envs import ENV_SPECS, make_env, specs
from evoac.errors import EvoacError

SRC = Path(evoac.__file__).resolve().parents[1]


@struct.dataclass
class CorridorState(environment.EnvState):
    position: jax.Array
    time: int


@struct.dataclass
class CorridorParams(environment.EnvParams):
    length: float = 4.0
    max_steps_in_episode: int = 12


class Corridor(environment.Environment):
    """Walk from cell 0 to cell `length`: actions left/right (or a move in [-1, 1])."""

    def __init__(self, continuous: bool = False):
        self.continuous = continuous

    @property
    def default_params(self) -> CorridorParams:
        return CorridorParams()

    def reset_env(self, key, params):
        state = CorridorState(position=jnp.float32(0.0), time=0)
        return self.observe(key, state, None, params), state

    def step_env(self, key, state, action, params):
        move = jnp.squeeze(action) if self.continuous else 2.0 * action - 1.0
        position = jnp.clip(state.position + move, 0.0, params.length)
        state = CorridorState(position=position, time=state.time + 1)
        at_goal = position >= params.length
        obs = self.observe(key, state, action, params)
        return obs, state, at_goal.astype(jnp.float32), at_goal, {}

    def observe(self, key, state, action, params):
        time_left = 1.0 - state.time / params.max_steps_in_episode
        return jnp.array([state.position / params.length, time_left], jnp.float32)

    def observation_space(self, params):
        return spaces.Box(0.0, 1.0, (2,), jnp.float32)

    def action_space(self, params):
        if self.continuous:
            return spaces.Box(-1.0, 1.0, (1,), jnp.float32)
        return spaces.Discrete(2)


def make_corridor():
    env = Corridor()
    return env, env.default_params


make_corridor.solve_score = 0.9  # what `--env test_api:make_corridor` reads


def make_continuous_corridor():
    env = Corridor(continuous=True)
    return env, env.default_params


RUN = {"seeds": 2, "eval_every": 8, "eval_episodes": 4, "progress": False}
"""Settings of every training run here: tiny."""
SMALL = {
    "a2c": {"max_episodes": 16},
    "ppo": {"max_steps": 64, "num_envs": 2, "num_steps": 16, "num_minibatches": 2},
    "es": {"max_episodes": 24, "population_size": 8},
    "es-best": {"max_episodes": 24, "population_size": 8},
    "vanilla-ea2c": {"max_episodes": 27, "population_size": 8},
    "ea2c": {"max_episodes": 24, "population_size": 4, "a2c_episodes": 2},
}
"""Per algorithm: a budget of a few iterations, and small populations."""


@pytest.fixture(scope="module", autouse=True)
def corridors():
    """Corridor-v0 (discrete) and CorridorContinuous-v0 registered in a copy of the registry."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(specs, "ENV_SPECS", dict(ENV_SPECS))
        yield (
            evoac.register_env("Corridor-v0", make_corridor, solve_score=0.9),
            evoac.register_env(
                "CorridorContinuous-v0", make_continuous_corridor, solve_score=0.9, horizon=10
            ),
        )


def test_register_env_reads_the_action_space_horizon_and_thresholds(corridors):
    discrete, continuous = corridors
    assert (discrete.action_space, discrete.num_actions, discrete.horizon) == ("discrete", 2, 12)
    assert (discrete.solve_score, discrete.threshold, discrete.gymnasium_id) == (0.9, 0.9, None)
    assert (continuous.action_space, continuous.action_dims, continuous.horizon) == (
        "continuous",
        1,
        10,
    )
    env, params, spec = make_env("CorridorContinuous-v0")
    assert spec is continuous and params.max_steps_in_episode == 10
    assert env.unwrapped.continuous  # wrapped to clip its actions, as the built-in boxes are
    with pytest.raises(EvoacError, match="'Corridor-v0' is already registered; pass replace="):
        evoac.register_env("Corridor-v0", make_continuous_corridor, solve_score=0.9)
    assert specs.ENV_SPECS["Corridor-v0"] is discrete


@pytest.mark.parametrize(
    ("env_id", "algo"),
    [("Corridor-v0", algo) for algo in SMALL]
    + [("CorridorContinuous-v0", algo) for algo in ("a2c", "es")],
)
def test_every_algorithm_trains_on_a_users_env(env_id, algo):
    run = evoac.train(algo, env=env_id, **RUN, **SMALL[algo])
    assert (run.summary["algo"], run.summary["env"], run.seeds) == (algo, env_id, [0, 1])
    assert run.path is None and run.summary["solve_score"] == 0.9
    curves = run.curves
    for row in run.per_seed:
        assert row["status"] in ("solved", "budget")
        rows = curves["seed"] == row["seed"]
        assert curves["iteration"][rows].tolist() == list(range(1, row["iterations"] + 1))
        assert curves["train_episodes"][rows][-1] == row["train_episodes"]
        assert curves["train_steps"][rows][-1] == row["train_steps"]
    env, params, _ = make_env(env_id)
    obs, _ = env.reset(jax.random.PRNGKey(0), params)
    action = run.policy(1)(np.asarray(obs))
    assert env.action_space(params).contains(jnp.asarray(action))


@pytest.fixture(scope="module")
def in_memory():
    return evoac.train("a2c", env="Corridor-v0", **RUN, **SMALL["a2c"])


TIMINGS = ("wall_time_s", "compile_time_s", "compiled_ahead_s", "steps_per_s")


def test_out_none_writes_nothing_and_save_writes_what_a_run_directory_holds(
    in_memory, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    direct = evoac.train("a2c", env="Corridor-v0", out="direct", **RUN, **SMALL["a2c"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["direct"]  # out=None wrote nothing
    saved = evoac.load_run(in_memory.save("saved"))
    assert sorted(saved.files) == sorted(direct.files) == sorted(in_memory.files)
    assert saved.files == in_memory.files
    for name in ("curves.csv", "policy_params.msgpack"):
        assert in_memory.files[name] == direct.files[name], name
    without_timings = [
        {k: v for k, v in r.summary.items() if k not in TIMINGS} for r in (saved, direct)
    ]
    assert without_timings[0] == without_timings[1]
    assert json.loads(saved.files["config.json"])["run"] == direct.config["run"]
    with pytest.raises(EvoacError, match="already holds a run"):
        in_memory.save("saved")
    in_memory.save("saved", overwrite=True)


def test_curves_are_the_columns_of_curves_csv(in_memory, tmp_path):
    path = in_memory.save(tmp_path / "run")
    from evoac.analysis import load_run as load_results

    results = load_results(path)  # the reader of `evoac plot`: [seed, iteration] matrices
    curves = in_memory.curves
    assert list(curves)[:2] == ["seed", "iteration"] and curves["seed"].dtype == np.int64
    for name, matrix in results.curves.items():
        for s, seed in enumerate(in_memory.seeds):
            rows = curves["seed"] == seed
            np.testing.assert_array_equal(curves[name][rows], matrix[s, : rows.sum()])


def test_policy_acts_as_load_policy_does(in_memory, tmp_path):
    path = in_memory.save(tmp_path / "run")
    observations = np.random.default_rng(0).uniform(0, 1, (32, 2)).astype(np.float32)
    for seed in in_memory.seeds:
        loaded = evoac.load_policy(path, seed=seed)
        np.testing.assert_array_equal(in_memory.policy(seed)(observations), loaded(observations))
    with pytest.raises(EvoacError, match="seed 7 is not in the run; expected one of 0..1"):
        in_memory.policy(7)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"algo": "nope"}, "unknown algorithm 'nope'; valid algorithms: a2c"),
        ({"env": "Pong-v9"}, "unknown environment 'Pong-v9'; valid ids: CartPole-v0"),
        ({"gama": 0.9}, "gama=0.9 is not a field of A2CConfig; valid fields: "),
        ({"gamma": 2.0}, "gamma=2.0 is out of range"),
        ({"gamma": "abc"}, "gamma='abc' is not a valid float"),
        ({"seeds": 0}, "seeds=0 is out of range; expected >= 1"),
        ({"eval_episodes": 0}, "eval_episodes=0 is out of range; expected >= 1"),
        ({"preset": "fast"}, "unknown preset 'fast' for a2c; valid presets: default"),
        ({"num_seeds": 3}, "num_seeds= is not a setting of train; use seeds="),
        ({"algo": "es", "max_episodes": 10}, "max_episodes=10 is below one iteration of es"),
        ({"max_episodes": 0}, "no training budget"),
    ],
)
def test_bad_settings_raise_the_clis_one_line_errors_and_write_nothing(kwargs, message, tmp_path):
    settings = {"algo": "a2c", "env": "Corridor-v0", "out": tmp_path / "run", **RUN} | kwargs
    with pytest.raises(EvoacError) as info:
        evoac.train(**settings)
    assert message in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "run").exists()


def test_cli_gives_the_same_messages(capsys):
    for argv, message in (
        (["--set", "gama=0.9"], "--set gama=0.9 is not a field of A2CConfig; valid fields: "),
        (["--preset", "fast"], "unknown preset 'fast' for a2c; valid presets: default"),
        (["--env", "Pong-v9"], "unknown environment 'Pong-v9'; valid ids: CartPole-v0"),
    ):
        with pytest.raises(SystemExit) as info:
            evoac.cli.main(["train", "a2c", *argv])
        assert info.value.code == 2
        assert message in capsys.readouterr().err


def test_load_run_refuses_what_holds_no_finished_run(in_memory, tmp_path):
    with pytest.raises(EvoacError, match="no such directory"):
        evoac.load_run(tmp_path / "missing")
    (tmp_path / "config.json").write_bytes(in_memory.files["config.json"])
    with pytest.raises(EvoacError, match="unfinished run; continue it with `evoac train --resume"):
        evoac.load_run(tmp_path)


class NotAnEnv:
    def reset(self):
        return 0


@pytest.mark.parametrize(
    ("make", "settings", "message"),
    [
        (make_corridor, {}, "solve_score missing; give the evaluation mean"),
        (make_corridor, {"solve_score": "high"}, "solve_score 'high' is not a finite number"),
        (make_corridor, {"solve_score": 1, "horizon": 0}, "horizon=0 is out of range"),
        (lambda: Corridor(), {"solve_score": 1}, "make() must return (env, env_params)"),
        (lambda: (NotAnEnv(), None), {"solve_score": 1}, "the env lacks reset_env, step_env"),
        (lambda: 1 / 0, {"solve_score": 1}, "make() raised ZeroDivisionError: division by zero"),
        ("make_corridor", {"solve_score": 1}, "make must be a callable"),
    ],
)
def test_register_env_refuses_what_it_cannot_train_on_in_one_line(make, settings, message):
    with pytest.raises(EvoacError) as info:
        evoac.register_env("Bad-v0", make, **settings)
    assert str(info.value).startswith("register_env('Bad-v0'): ")
    assert message in str(info.value) and "\n" not in str(info.value)
    assert "Bad-v0" not in specs.ENV_SPECS


@pytest.mark.parametrize(
    ("env_id", "message"),
    [
        ("no_such_module_here:make", "no module 'no_such_module_here'; is the directory holding"),
        ("test_api:make_nothing", "module test_api has no 'make_nothing'"),
        ("test_api:make_continuous_corridor", "set make_continuous_corridor.solve_score"),
        ("test_api:", "is not of the form package.module:make"),
    ],
)
def test_env_module_errors_are_one_line(env_id, message):
    with pytest.raises(EvoacError) as info:
        make_env(env_id)
    assert str(info.value).startswith(f"--env {env_id!r}")
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_registered_env_shows_in_evoac_list(capsys):
    evoac.cli.main(["list"])
    rows = [line for line in capsys.readouterr().out.splitlines() if "Corridor" in line]
    assert len(rows) == 2 and "Corridor-v0" in rows[0] and "solve score 0.9" in rows[0]


def test_the_cli_trains_and_evaluates_an_env_named_as_module_make(tmp_path):
    """`--env test_api:make_corridor` in a fresh process: this module on PYTHONPATH."""
    path = os.pathsep.join([str(SRC), str(Path(__file__).parent)])
    env = {**os.environ, "PYTHONPATH": path}
    train = [
        sys.executable, "-m", "evoac.cli", "train", "es-best", "--env", "test_api:make_corridor",
        "--seeds", "2", "--max-episodes", "24", "--set", "population_size=8",
        "--eval-every", "8", "--eval-episodes", "4", "--out", "run", "--quiet",
    ]  # fmt: skip
    evaluate = [sys.executable, "-m", "evoac.cli", "eval", "run", "--backend", "gymnax"]
    for command in (train, evaluate):
        proc = subprocess.run(
            command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 0, proc.stderr
    run = evoac.load_run(tmp_path / "run")
    assert run.summary["env"] == "test_api:make_corridor" and run.summary["solve_score"] == 0.9
    assert "gymnax" in json.loads(run.files["eval.json"])
