"""Gymnasium envs stepped on the host (`--env gymnasium/ID`, `evoac.envs.host`): every algorithm
trains there and counts exactly the steps the host took, an error inside the user's env ends
the run in one line with its checkpoint intact, and the run then resumes to the results of an
uninterrupted one."""

import dataclasses
import json
import multiprocessing
import threading
import time

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control import CartPoleEnv

from evoac.algorithms.registry import ALGORITHMS, build_config, get_entry
from evoac.cli import main
from evoac.envs import episode_returns, get_env_spec, gym_vector, host, make_env
from evoac.envs.host import HostEnvError
from evoac.errors import EvoacError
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
    from evoac.algorithms.a2c import NSTEP_ONLY

    fields = {f.name for f in dataclasses.fields(get_entry(algo).config_cls)}
    if "mode" in fields:  # an A2C learner in its episodic mode reads no rollout fields
        fields -= set(NSTEP_ONLY)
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


HOST_ALGORITHMS = [a for a in ALGORITHMS if get_entry(a).host_envs]


@pytest.mark.parametrize("algo", HOST_ALGORITHMS)
def test_every_algorithm_counts_the_steps_the_host_took(algo, tmp_path):
    config = small_config(algo)
    built = get_entry(algo).build(config, *make_env(ENV_ID)[:2], 60)
    per_iteration = built.episodes_per_iteration
    budget = {"max_episodes": 16 * per_iteration, "eval_every": 8 * per_iteration}
    fixed_rollouts = getattr(built, "learner", built).steps_per_iteration > 0
    if fixed_rollouts:  # PPO and its hybrids: a step budget of whole iterations
        steps = max(4 * 2 * 30, 2 * built.step_range[0])
        budget = {"max_episodes": 0, "max_steps": steps, "eval_every": 2 * per_iteration}
    run = dataclasses.replace(RUN, algo=algo, **budget)
    summary = train(run, config, out=tmp_path, progress=False)
    # Every host step is a training step or an evaluation's (none masked, none lost).
    assert CountedCartPole.steps == summary["train_steps_total"] + eval_steps(tmp_path)
    assert summary["train_steps_total"] > 0
    if not fixed_rollouts:
        assert [s["train_episodes"] for s in summary["per_seed"]] == [run.max_episodes] * 2


def test_an_algorithm_that_copies_env_states_is_refused_on_host_envs(capsys):
    refused = [a for a in ALGORITHMS if a not in HOST_ALGORITHMS]
    assert refused == ["eppo"]  # its members continue their parent's running episodes
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "eppo", "--env", ENV_ID, "--seeds", "1", "--max-steps", "1000"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1
    assert f"--env {ENV_ID}: eppo copies running env states" in err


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
    assert "--num-envs applies to the algorithms that step envs side by side (a2c, ppo" in (
        capsys.readouterr().err
    )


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


# ---- the fast path against the plain one ---------------------------------------------------


def test_fast_callbacks_and_direct_time_limit_equal_the_plain_path(monkeypatch):
    """`buffer_callback` and envs stepped under their time limit directly (the fast path)
    give what `pure_callback` and Gymnasium's wrappers give, episodes and auto-resets alike."""

    def policy(obs, key):  # mostly balancing: some episodes fall, some reach the time limit
        balance = (obs[2] + obs[3] > 0).astype(jnp.int32)
        return jnp.where(jax.random.bernoulli(key, 0.7), balance, 1 - balance)

    def run():
        env, env_params, spec = make_env(ENV_ID)

        def auto_reset_steps(key):  # `step`, as PPO rolls out: 150 steps of 3 lanes
            obs, state = jax.vmap(env.reset)(jax.random.split(key, 3))

            def one(carry, step_key):
                obs, state = carry
                keys = jax.random.split(step_key, 3)
                action = jax.vmap(policy)(obs, keys)
                obs, state, reward, term, trunc, info = jax.vmap(env.step)(keys, state, action)
                return (obs, state), (obs, reward, term, trunc, info["final_observation"])

            return jax.lax.scan(one, (obs, state), jax.random.split(key, 150))[1]

        key = jax.random.PRNGKey(5)
        episodes = jax.jit(lambda k: episode_returns(env, env_params, policy, k, 60, 4))(key)
        return jax.tree.map(np.asarray, (episodes, jax.jit(auto_reset_steps)(key)))

    fast = run()
    monkeypatch.setattr(host, "FAST_CALLBACKS", False)
    monkeypatch.setattr(gym_vector, "STEP_UNWRAPPED", False)
    plain = run()
    jax.tree.map(np.testing.assert_array_equal, fast, plain)
    truncated = fast[1][3]
    assert truncated.any() and fast[1][2].any()  # both ends of an episode were exercised


# ---- async: worker processes -----------------------------------------------------------------

FLAKY_ID = "gymnasium/evoac-test/FlakyCartPole-v0"
gymnasium.register(
    FLAKY_ID[len("gymnasium/") :], entry_point="gym_test_envs:FlakyCartPole", max_episode_steps=60
)
ASYNC_ARGS = ["train", "a2c", "--env", FLAKY_ID, "--seeds", "2", "--max-episodes", "40"]
ASYNC_ARGS += ["--eval-every", "8", "--eval-episodes", "2", "--chunk-blocks", "1", "--quiet"]
ASYNC_ARGS += ["--no-early-stop"]


def no_env_workers() -> bool:
    return not [p for p in multiprocessing.active_children() if p.name == "evoac-env-worker"]


def unplug_after_first_checkpoint(out, fail_file) -> threading.Thread:
    """Break the env (create `fail_file`) once `out` holds its first checkpoint."""

    def watch():
        while not (out / CHECKPOINT_FILE).exists():
            time.sleep(0.002)
        fail_file.touch()

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    return watcher


def test_async_workers_fail_in_one_line_resume_and_train_as_sync(tmp_path, capsys, monkeypatch):
    fail_file = tmp_path / "unplugged"
    monkeypatch.setenv("EVOAC_TEST_FAIL_FILE", str(fail_file))
    out = tmp_path / "async"
    watcher = unplug_after_first_checkpoint(out, fail_file)
    with pytest.raises(SystemExit) as exit_info:
        main([*ASYNC_ARGS, "--vector-mode", "async", "--out", str(out)])
    watcher.join()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"--env {FLAKY_ID}: the env raised RuntimeError: sensor unplugged in step()" in err
    assert "of an episode" in err and f"evoac train --resume {out}" in err
    assert no_env_workers()
    assert json.loads((out / "config.json").read_text())["run"]["vector_mode"] == "async"

    fail_file.unlink()  # the user fixes the env
    assert resume(out, progress=False)["resumes"] == 1
    assert no_env_workers()
    sync = tmp_path / "sync"
    main([*ASYNC_ARGS, "--out", str(sync)])
    # Episodes are seeded from JAX keys: where the envs run changes nothing.
    assert (out / "curves.csv").read_text() == (sync / "curves.csv").read_text()


def test_no_env_worker_outlives_ctrl_c(tmp_path, ctrl_c_after_first_checkpoint):
    run = RunConfig(
        algo="ppo", env_id=FLAKY_ID, num_seeds=1, max_episodes=0, max_steps=50 * 2 * 30,
        eval_every=2, eval_episodes=1, chunk_blocks=1, vector_mode="async",
    )  # fmt: skip
    out = tmp_path / "run"
    ctrl_c_after_first_checkpoint(lambda: train(run, small_config("ppo"), out=out), out)
    assert no_env_workers()


def test_vector_mode_is_for_gymnasium_envs(capsys):
    for args in (["--vector-mode", "async"], ["--env", ENV_ID, "--vector-mode", "threads"]):
        with pytest.raises(SystemExit) as exit_info:
            main(["train", "a2c", *args, "--quiet"])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--vector-mode" in err, err
