"""Trained policies outside evoac: plain numpy callables, real Gymnasium, GIFs.

Parity tolerance (stated here, used below). Gymnasium's CartPole integrates in float64 and
gymnax's in float32, and their start states come from different random streams, so returns
agree only statistically: the overall mean returns of the two backends must differ by at most
4 standard errors of their difference plus 1. Started from the *same* state, a greedy policy
must score the same return in at least 90% of episodes (typically 97-100%; the rest is the
float32/float64 drift on chaotic episodes).
"""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest

from evoac import cli, distributions
from evoac.envs import action_bounds, gymnasium_twins, make_env, rollout
from evoac.interop import evaluate_run, make_gymnasium_env
from evoac.policy import load_run


def test_same_start_state_same_return_in_gymnasium_and_gymnax(trained):
    run = load_run(trained)
    env, env_params, spec = make_env(run.run.env_id)
    gym_env = make_gymnasium_env(run.run.env_id)
    identical = total = 0
    for seed in run.seeds:
        params = run.params_of(seed)

        def greedy(obs, key, params=params):
            return distributions.act(run.algorithm.actor, params, obs, key, greedy=True)

        keys = jax.random.split(jax.random.PRNGKey(seed), 30)
        episodes = jax.jit(jax.vmap(lambda k: rollout(env, env_params, greedy, k, spec.horizon)))
        trajectories = episodes(keys)
        policy = run.policy(seed)
        for i in range(len(keys)):
            start = np.asarray(trajectories.obs[i, 0], dtype=np.float64)
            gym_env.reset(seed=i)
            gym_env.unwrapped.state = start.copy()  # CartPole's state is its observation
            obs, ret, done = start.astype(np.float32), 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = gym_env.step(policy(obs))
                ret += reward
                done = terminated or truncated
            identical += ret == float(trajectories.episode_return[i])
            total += 1
    assert identical >= 0.9 * total, f"{identical}/{total} identical returns"


def test_gymnasium_mean_return_agrees_with_gymnax(trained):
    scores = {
        backend: evaluate_run(trained, episodes=40, backend=backend, write=False)
        for backend in ("gymnasium", "gymnax")
    }
    n = 40 * 3
    se = math.sqrt(sum(s["std_return"] ** 2 / n for s in scores.values()))
    gym, jax_mean = scores["gymnasium"]["mean_return"], scores["gymnax"]["mean_return"]
    assert abs(gym - jax_mean) <= 4 * se + 1.0, (gym, jax_mean, se)
    assert 10 < jax_mean < 200  # the policies are neither random nor perfect


def test_eval_command_prints_and_merges_backends_into_eval_json(trained, capsys):
    cli.main(["eval", str(trained), "--episodes", "5"])
    cli.main(["eval", str(trained), "--episodes", "5", "--backend", "gymnax"])
    printed = capsys.readouterr().out
    assert "in gymnasium, 5 episodes x 3 seeds (greedy): mean return" in printed
    assert "in gymnax, 5 episodes x 3 seeds" in printed
    record = json.loads((trained / "eval.json").read_text())
    assert record["env"] == "CartPole-v0" and record["algo"] == "a2c"
    for backend in ("gymnasium", "gymnax"):
        rows = record[backend]["per_seed"]
        assert [r["seed"] for r in rows] == [0, 1, 2]
        assert all(0 < r["mean_return"] <= 200 for r in rows)


def one_line_error(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    return err


def test_eval_and_render_refuse_bad_input_with_one_line(trained, tmp_path, capsys):
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "config.json").write_text((trained / "config.json").read_text())
    gif = str(tmp_path / "x.gif")
    cases = {
        "policy_params.msgpack": ["eval", str(unfinished)],
        "no such directory": ["eval", str(tmp_path / "missing")],
        "--backend 'mujoco'": ["eval", str(trained), "--backend", "mujoco"],
        "--episodes 0": ["eval", str(trained), "--episodes", "0"],
        "seed 5 is not in the run": ["render", str(trained), "--seed", "5", "--out", gif],
        "must end in .gif": ["render", str(trained), "--out", str(tmp_path / "x.png")],
        "does not exist": ["render", str(trained), "--out", str(tmp_path / "no" / "x.gif")],
        "--fps 0": ["render", str(trained), "--out", gif, "--fps", "0"],
    }
    for needle, argv in cases.items():
        assert needle in one_line_error(argv, capsys)
    assert not (tmp_path / "x.gif").exists()


def test_render_writes_a_gif_of_one_episode(trained, tmp_path, capsys):
    pytest.importorskip("pygame")
    image = pytest.importorskip("PIL.Image")
    gif = tmp_path / "episode.gif"
    cli.main(["render", str(trained), "--seed", "2", "--out", str(gif)])
    printed = capsys.readouterr().out
    assert "CartPole-v0 seed 2: return" in printed
    assert gif.stat().st_size > 1000
    with image.open(gif) as frames:
        assert frames.format == "GIF" and frames.size == (600, 400)
        assert frames.n_frames >= 2  # identical consecutive frames are merged


@pytest.mark.parametrize("env_id", [spec.id for spec in gymnasium_twins()])
def test_every_gymnasium_twin_exists_with_the_same_horizon(env_id):
    env = make_gymnasium_env(env_id)  # raises if the step limits differ
    gym_obs, _ = env.reset(seed=0)
    jax_env, env_params, _ = make_env(env_id)
    assert gym_obs.shape == jax_env.observation_space(env_params).shape
    space = jax_env.action_space(env_params)
    if hasattr(space, "n"):
        assert env.action_space.n == space.n
    else:  # the same box
        assert env.action_space.shape == space.shape
        bounds = (tuple(env.action_space.low), tuple(env.action_space.high))
        assert bounds == action_bounds(jax_env, env_params)
    env.close()
