"""Gymnasium envs stepped on the host (`--env gymnasium/ID`, `evoac.envs.host`): every algorithm
trains there and counts exactly the steps the host took, an error inside the user's env ends
the run in one line with its checkpoint intact, and the run then resumes to the results of an
uninterrupted one."""

import dataclasses
import json

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control import CartPoleEnv

from evoac.algorithm import step_bounds
from evoac.cli import main
from evoac.envs import EvoacError, episode_returns, get_env_spec, make_env
from evoac.envs.host import HostEnvError
from evoac.registry import ALGORITHMS, build_config, get_entry
from evoac.runner import CHECKPOINT_FILE, RunConfig, Trainer, resume, run_trainer, train


class CountedCartPole(CartPoleEnv):
    """Gymnasium's CartPole that counts the steps all its copies take, and raises at step
    `fail_at` of that count when it is set."""

    steps = 0
    fail_at: int | None = None

    def step(self, action):
        CountedCartPole.steps += 1
        if CountedCartPole.fail_at is not None and CountedCartPole.steps >= CountedCartPole.fail_at:
            raise RuntimeError("sensor unplugged")
        return super().step(action)


GYM_ID = "evoac-test/CountedCartPole-v0"
ENV_ID = f"gymnasium/{GYM_ID}"
gymnasium.register(GYM_ID, entry_point=CountedCartPole, max_episode_steps=60, reward_threshold=55.0)

SMALL = {"population_size": 4, "a2c_episodes": 1, "ppo_updates": 1, "num_envs": 2, "num_steps": 30}
"""Overrides (where a config has the field) that keep every algorithm's compile small."""


@pytest.fixture(autouse=True)
def fresh_counter():
    CountedCartPole.steps, CountedCartPole.fail_at = 0, None
    yield
    CountedCartPole.fail_at = None


def small_config(algo: str):
    fields = {f.name for f in dataclasses.fields(get_entry(algo).config_cls)}
    return build_config(algo, overrides={k: v for k, v in SMALL.items() if k in fields})


def eval_steps(out) -> int:
    """Env steps of the run's evaluations: CartPole pays 1 a step, so a return is a length."""
    curves = np.genfromtxt(out / "curves.csv", delimiter=",", names=True)
    returns = curves["eval_return_mean"]
    return round(float(np.nansum(returns) * RUN.eval_episodes))


RUN = RunConfig(env_id=ENV_ID, num_seeds=2, eval_every=8, eval_episodes=3, early_stop=False)


def test_gymnasium_spec_takes_the_time_limit_and_thresholds():
    spec = get_env_spec(ENV_ID)
    assert (spec.horizon, spec.threshold, spec.solve_score) == (60, 55.0, 55.0)
    assert (spec.num_actions, spec.gymnasium_id) == (2, GYM_ID)
    twin = get_env_spec("gymnasium/CartPole-v1")  # evoac's CartPole-v1 scores it the same
    assert (twin.horizon, twin.threshold, twin.solve_score) == (500, 500.0, 475.0)
    with pytest.raises(EvoacError, match="Gymnasium has no environment"):
        get_env_spec("gymnasium/NoSuchEnv-v0")


HOST_GAPS = {
    "eppo": "eppo's members copy the parent's PPO env states, which on the host are one "
    "running Gymnasium env each: the copies' steps are not all the host's (open)"
}


@pytest.mark.parametrize(
    "algo",
    [
        pytest.param(a, marks=pytest.mark.xfail(reason=HOST_GAPS[a], strict=True))
        if a in HOST_GAPS
        else a
        for a in ALGORITHMS
    ],
)
def test_every_algorithm_counts_the_steps_the_host_took(algo, tmp_path):
    config = small_config(algo)
    built = get_entry(algo).build(config, *make_env(ENV_ID)[:2], 60)
    per_iteration = built.episodes_per_iteration
    budget = {"max_episodes": 16 * per_iteration, "eval_every": 8 * per_iteration}
    fixed_rollouts = hasattr(getattr(built, "learner", built), "steps_per_iteration")
    if fixed_rollouts:  # PPO and its hybrids: a step budget of whole iterations
        steps = max(4 * 2 * 30, 2 * step_bounds(built, 60)[0])
        budget = {"max_episodes": 0, "max_steps": steps, "eval_every": 2 * per_iteration}
    run = dataclasses.replace(RUN, algo=algo, **budget)
    summary = train(run, config, out=tmp_path, progress=False)
    # Every host step is a training step or an evaluation's (none masked, none lost).
    assert CountedCartPole.steps == summary["train_steps_total"] + eval_steps(tmp_path)
    assert summary["train_steps_total"] > 0
    if not fixed_rollouts:
        assert [s["train_episodes"] for s in summary["per_seed"]] == [run.max_episodes] * 2


def test_the_host_path_is_deterministic_and_skips_masked_steps():
    env, env_params, spec = make_env(ENV_ID)

    def policy(obs, key):
        return jax.random.bernoulli(key).astype(jnp.int32)

    returns = jax.jit(lambda key: episode_returns(env, env_params, policy, key, spec.horizon, 5))
    first, lengths = returns(jax.random.PRNGKey(3))
    assert CountedCartPole.steps == int(lengths.sum())  # finished lanes stepped on, skipped
    again, _ = returns(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(first, again)
    assert len(env.pool) == 5


def test_a_lost_episode_restarts_truncated_at_its_last_observation():
    env, _, _ = make_env(ENV_ID)
    handles = np.array([[7, 1], [0, 3]], np.int32)  # nothing the pool ever handed out
    keys = np.zeros((2, 2), np.uint32)
    obs, new_handles, rewards, terminated, truncated, lost, final = env.pool.step(
        handles, np.array([0, 1]), keys
    )
    assert lost.all() and truncated.all() and not terminated.any() and not rewards.any()
    assert len({tuple(h) for h in new_handles}) == 2 and CountedCartPole.steps == 0


def test_an_error_in_the_env_is_one_line_and_the_run_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "a2c", "--env", ENV_ID, "--seeds", "2", "--max-episodes", "40"]
    args += ["--eval-every", "8", "--eval-episodes", "2", "--chunk-blocks", "1", "--quiet"]
    args += ["--no-early-stop", "--out", str(out)]
    CountedCartPole.fail_at = 700  # past the first block and its evaluation
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"--env {ENV_ID}" in err and "RuntimeError: sensor unplugged in step()" in err
    assert f"evoac train --resume {out}" in err
    assert (out / CHECKPOINT_FILE).exists()

    CountedCartPole.fail_at = None  # the user fixes the env
    resumed = resume(out, progress=False)
    assert resumed["resumes"] == 1
    fresh = tmp_path / "fresh"
    run = RunConfig(
        algo="a2c", env_id=ENV_ID, num_seeds=2, max_episodes=40, eval_every=8,
        eval_episodes=2, chunk_blocks=1, early_stop=False,
    )  # fmt: skip
    run_trainer(Trainer(run, build_config("a2c")), fresh, progress=False)
    # Episodes are seeded from JAX keys: the resumed run is the uninterrupted one.
    assert (out / "curves.csv").read_text() == (fresh / "curves.csv").read_text()


def test_an_error_in_reset_names_the_reset(tmp_path):
    class BrokenReset(CartPoleEnv):
        def reset(self, **kwargs):
            raise ValueError("no such start state")

    gymnasium.register("evoac-test/BrokenReset-v0", entry_point=BrokenReset, max_episode_steps=20)
    run = RunConfig(algo="ppo", env_id="gymnasium/evoac-test/BrokenReset-v0", num_seeds=1)
    with pytest.raises(HostEnvError, match=r"ValueError: no such start state in reset\(\)"):
        train(run, small_config("ppo"), progress=False)


def test_bad_gymnasium_ids_are_one_line_errors(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "a2c", "--env", "gymnasium/NoSuchEnv-v0", "--quiet"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gymnasium/NoSuchEnv-v0" in err


def test_num_envs_sets_the_envs_side_by_side(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "es", "--num-envs", "4", "--quiet"])
    assert exit_info.value.code == 2
    assert "--num-envs applies to a2c, ppo" in capsys.readouterr().err


@pytest.mark.slow
def test_a2c_learns_cartpole_v1_on_the_host(tmp_path):
    run = RunConfig(
        algo="a2c", env_id="gymnasium/CartPole-v1", num_seeds=2, max_episodes=150,
        eval_every=150, eval_episodes=5,
    )  # fmt: skip
    # 150 episodes: the last 50 returns are 3 to 8 times the first 50's (seeds 0 to 5 checked);
    # later episodes run long, so 300 cost four times the host steps.
    train(run, out=tmp_path, progress=False)
    curves = np.genfromtxt(tmp_path / "curves.csv", delimiter=",", names=True)
    for seed in np.unique(curves["seed"]):
        returns = curves["return_mean"][curves["seed"] == seed]
        assert returns[-50:].mean() > 2 * returns[:50].mean()
    assert json.loads((tmp_path / "summary.json").read_text())["env"] == "gymnasium/CartPole-v1"
