"""Continuous actions end to end: training on Pendulum-v1, the loaded policy's actions inside
the bounds, evaluation on both backends, rendering, and one-line errors for settings of the
other action type."""

import contextlib
import csv
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evoac
from evoac import interop
from evoac.algorithms.registry import build_config, get_entry
from evoac.cli import main
from evoac.runner import RunConfig, train


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("continuous") / "a2c"
    run = RunConfig(
        algo="a2c", env_id="Pendulum-v1", num_seeds=2, max_episodes=6, eval_every=3,
        eval_episodes=3, early_stop=False,
    )  # fmt: skip
    train(run, build_config("a2c", overrides={"log_std_init": -0.5}), out=out, progress=False)
    return out


def test_a_loaded_gaussian_policy_gives_float_actions_inside_the_bounds(pendulum_run):
    obs = np.random.default_rng(0).normal(size=(64, 3)) * [1.0, 1.0, 8.0]
    for stochastic in (False, True):
        policy = evoac.load_policy(pendulum_run, seed=1, stochastic=stochastic, rng=0)
        one = policy(obs[0])
        assert one.shape == (1,) and one.dtype == np.float32
        batch = policy(obs)
        assert batch.shape == (64, 1) and batch.dtype == np.float32
        assert (np.abs(batch) <= 2.0).all()
    greedy = evoac.load_policy(pendulum_run, seed=1)
    np.testing.assert_array_equal(greedy(obs), greedy(obs))
    means = np.asarray(greedy.logits(obs))[:, :1]
    np.testing.assert_array_equal(greedy(obs), np.clip(means, -2.0, 2.0).astype(np.float32))


@pytest.mark.parametrize("backend", ["gymnax", "gymnasium"])
def test_a_gaussian_policy_evaluates_on_both_backends(pendulum_run, backend):
    result = interop.evaluate_run(pendulum_run, episodes=3, backend=backend, write=False)
    means = [row["mean_return"] for row in result["per_seed"]]
    assert len(means) == 2 and all(-16.3 * 200 <= m <= 0 for m in means)


def test_a_gaussian_policy_renders(pendulum_run, tmp_path):
    pytest.importorskip("pygame")
    result = interop.render_episode(pendulum_run, tmp_path / "pendulum.gif")
    assert (tmp_path / "pendulum.gif").stat().st_size > 0 and result["steps"] == 200


@pytest.mark.parametrize("greedy", [True, False])
def test_es_candidates_act_with_the_mean_or_a_draw(pendulum, greedy):
    env, env_params, spec = pendulum
    config = build_config("es-best", overrides={"greedy_actions": greedy})
    es = get_entry("es-best").build(config, env, env_params, spec.horizon)
    params = es.policy_params(es.init(jax.random.PRNGKey(0)))
    obs = jnp.array([1.0, 0.0, 0.5])
    means = es.actor.apply(params, obs)[:1]
    actions = [es.candidate_action(params, obs, jax.random.PRNGKey(k)) for k in range(2)]
    if greedy:
        np.testing.assert_allclose(actions[0], means, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(actions[0], actions[1])
    else:
        assert not np.allclose(actions[0], actions[1])


@pytest.mark.parametrize("algo", ["a2c", "es", "ea2c"])
def test_a_continuous_only_setting_on_a_discrete_env_is_one_line_and_exit_2(algo, tmp_path):
    err = io.StringIO()
    argv = ["train", algo, "--set", "log_std_init=-0.5", "--out", str(tmp_path / "run")]
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit:
        main(argv)
    assert exit.value.code == 2
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1
    assert "log_std_init=-0.5 applies only to continuous action spaces" in lines[0]
    assert not (tmp_path / "run").exists()


def test_a2c_learns_to_swing_the_pendulum_up(tmp_path):
    run = RunConfig(
        algo="a2c", env_id="Pendulum-v1", num_seeds=2, max_episodes=3000, eval_every=1000,
        eval_episodes=10, early_stop=False,
    )  # fmt: skip
    out = tmp_path / "a2c"
    train(run, build_config("a2c", preset="pendulum"), out=out, progress=False)
    with open(out / "curves.csv") as f:
        rows = [row for row in csv.DictReader(f) if row["eval_return_mean"] not in ("", "nan")]
    evaluations = {}
    for row in rows:
        evaluations.setdefault(int(row["train_episodes"]), []).append(
            float(row["eval_return_mean"])
        )
    assert np.mean(evaluations[1000]) < -800  # about -1100 (a random policy: about -1200)
    assert np.mean(evaluations[3000]) > -600  # about -330
