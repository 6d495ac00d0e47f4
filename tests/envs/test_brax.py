"""Brax envs (`evoac.envs.brax`): the adapter against raw Brax, a tiny PPO run, bad input.

The Brax tests skip where the `brax` extra is not installed (CI installs it); each compile of
a Brax step takes 15-50 s on a CPU, so there are few of them, sharing one env.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evoac
from evoac import cli
from evoac.envs import make_env, rollout
from evoac.envs.brax import BACKENDS, BRAX_SPECS
from evoac.envs.rollouts import _episode_keys

ENV_ID = "brax/inverted_pendulum"


def one_line_error(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_a_brax_id_without_the_extra_says_which_extra_to_install(capsys, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "brax", None)  # as if not installed: importing it fails
    argv = ["train", "ppo", "--env", ENV_ID, "--seeds", "1", "--out", str(tmp_path / "run")]
    err = one_line_error(capsys, argv)
    assert ENV_ID in err and "pip install 'evoac[brax]'" in err
    cli.main(["list"])
    assert "brax/ needs pip install 'evoac[brax]'" in capsys.readouterr().out


@pytest.mark.parametrize(
    "env_id, valid", [("brax/hoper", list(BRAX_SPECS)), ("brax/hopper@fast", list(BACKENDS))]
)
def test_an_unknown_brax_env_or_backend_lists_the_valid_ones(capsys, tmp_path, env_id, valid):
    argv = ["train", "ppo", "--env", env_id, "--seeds", "1", "--out", str(tmp_path / "run")]
    err = one_line_error(capsys, argv)
    assert env_id in err and all(name in err for name in valid), err


@pytest.fixture(scope="module")
def pendulum_env():
    """`(env, env_params, spec, raw)`: the adapted env and Brax's own, the same physics."""
    envs = pytest.importorskip("brax.envs")
    env, env_params, spec = make_env(ENV_ID)
    return env, env_params, spec, envs.get_environment("inverted_pendulum", backend="positional")


@pytest.fixture(scope="module")
def pushed_rollout(pendulum_env):
    """`rollout(key, push, env_params)`: an episode whose policy pushes the cart with a
    constant force (traced with the env params: one compile for every test here)."""
    env, _, spec, _ = pendulum_env

    def episode(key, push, env_params):
        policy = lambda obs, k: jnp.full((1,), push)  # noqa: E731
        return rollout(env, env_params, policy, key, spec.horizon)

    return jax.jit(episode)


def test_the_adapter_ends_episodes_where_raw_brax_does(pendulum_env, pushed_rollout):
    env, env_params, spec, raw = pendulum_env
    key, push = jax.random.PRNGKey(3), 0.3  # the pole falls in a few dozen steps
    traj = pushed_rollout(key, push, env_params)

    def raw_step(state, _):
        state = raw.step(state, jnp.full((1,), push))
        return state, (state.obs, state.reward, state.done)

    start = raw.reset(_episode_keys(key)[0])
    _, (obs, rewards, done) = jax.jit(lambda s: jax.lax.scan(raw_step, s, None, 100))(start)
    length = int(np.argmax(np.asarray(done) > 0.5)) + 1  # raw Brax's first done
    assert 1 < length < 100
    assert int(traj.length) == length
    np.testing.assert_array_equal(traj.terminated, np.arange(spec.horizon) == length - 1)
    assert not traj.truncated.any()
    np.testing.assert_allclose(traj.obs[0], start.obs)
    np.testing.assert_allclose(traj.obs[1:length], obs[: length - 1], rtol=1e-6)
    np.testing.assert_array_equal(traj.rewards[:length], rewards[:length])
    assert float(traj.episode_return) == length  # +1 a step while the pole is up


def test_the_time_limit_truncates_and_does_not_terminate(pendulum_env, pushed_rollout):
    _, env_params, spec, _ = pendulum_env
    traj = pushed_rollout(jax.random.PRNGKey(0), 0.0, env_params.replace(max_steps_in_episode=5))
    assert int(traj.length) == 5  # no push: the pole is still up when time runs out
    np.testing.assert_array_equal(traj.truncated, np.arange(spec.horizon) == 4)
    assert not traj.terminated.any()


def test_ppo_trains_on_a_brax_env(pendulum_env):
    run = evoac.train(
        "ppo",
        ENV_ID,
        seeds=1,
        max_steps=512,
        num_envs=4,
        num_steps=64,
        num_minibatches=2,
        update_epochs=1,
        eval_every=10_000,
        eval_episodes=2,
        progress=False,
    )
    seed = run.summary["per_seed"][0]
    assert seed["train_steps"] == 512 and seed["train_episodes"] >= 1
    assert np.isfinite(seed["final_eval_return"])
