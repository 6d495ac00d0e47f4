"""Environment specs, masked whole-episode rollouts (pinned to a plain masked scan), and
parity with the Gymnasium twins."""

import dataclasses
import itertools
import subprocess
import sys
import warnings

import gymnasium
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac.envs import (
    ENV_SPECS,
    QUEUE_BLOCK,
    ClipActions,
    EnvSpec,
    action_bounds,
    env_dims,
    episode_returns,
    get_env_spec,
    gymnasium_twins,
    make_env,
    queued_episode_returns,
    register_env,
    rollout,
    specs,
)
from evoac.envs.rollouts import _any_lane, _write_row
from evoac.errors import EvoacError
from evoac.interop import make_gymnasium_env


def random_policy(obs, key):
    return jax.random.randint(key, (), 0, 2)


def balancing_policy(obs, key):
    """A hand-tuned linear controller that keeps CartPole up for well over 200 steps."""
    return (obs[2] + 0.5 * obs[3] + 0.05 * obs[0] + 0.1 * obs[1] > 0).astype(jnp.int32)


def batch_rollout(env_tuple, policy, horizon, num_episodes, seed=0):
    env, params, _ = env_tuple
    keys = jax.random.split(jax.random.PRNGKey(seed), num_episodes)
    run = jax.jit(jax.vmap(lambda k: rollout(env, params, policy, k, horizon)))
    return jax.tree.map(np.asarray, run(keys))


@pytest.mark.parametrize(
    ("env_id", "horizon", "threshold", "solve_score", "num_actions"),
    [
        ("CartPole-v0", 200, 200, 195, 2),
        ("CartPole-v1", 500, 500, 475, 2),
        ("MountainCar-v0", 200, -110, -110, 3),
        ("Acrobot-v1", 500, -100, -100, 3),
    ],
)
def test_env_specs_and_horizon_applied(env_id, horizon, threshold, solve_score, num_actions):
    env, params, spec = make_env(env_id)
    assert (spec.horizon, spec.threshold, spec.solve_score) == (horizon, threshold, solve_score)
    assert params.max_steps_in_episode == horizon
    assert spec.action_space == "discrete" and spec.num_actions == num_actions
    assert env.action_space(params).n == num_actions
    assert spec.gymnasium_id == env_id  # the built-in ids are Gymnasium's
    _, made = spec.make()
    assert made.max_steps_in_episode == horizon


@pytest.mark.parametrize(
    ("env_id", "horizon", "threshold", "solve_score", "bound"),
    [("Pendulum-v1", 200, -200, -200, 2.0), ("MountainCarContinuous-v0", 999, 90, 90, 1.0)],
)
def test_continuous_env_specs_their_dims_and_bounds(env_id, horizon, threshold, solve_score, bound):
    env, params, spec = make_env(env_id)
    assert (spec.horizon, spec.threshold, spec.solve_score) == (horizon, threshold, solve_score)
    assert params.max_steps_in_episode == horizon and spec.gymnasium_id == env_id
    assert spec.action_space == "continuous" and spec.action_dims == 1
    assert env_dims(env, params)[1] == 1
    assert action_bounds(env, params) == ((-bound,), (bound,))
    assert isinstance(env, ClipActions)
    wrong = dataclasses.replace(spec, action_dims=2)
    with pytest.raises(EvoacError, match="action_dims=2, but the env's action box has 1"):
        wrong.make()


def test_a_continuous_env_sees_its_actions_clipped_to_the_bounds():
    # MountainCarContinuous charges its energy cost on the action it is given: clipped here.
    env, params, _ = make_env("MountainCarContinuous-v0")
    _, state = env.reset_env(jax.random.PRNGKey(0), params)
    step = jax.jit(lambda a: env.step_env(jax.random.PRNGKey(0), state, a, params))
    np.testing.assert_array_equal(step(jnp.array([5.0]))[0], step(jnp.array([1.0]))[0])
    assert float(step(jnp.array([5.0]))[2]) == pytest.approx(-0.1)
    assert float(env.unwrapped.step_env(jax.random.PRNGKey(0), state, 5.0, params)[2]) < -2


def test_an_env_without_a_gymnasium_twin_builds_and_is_left_out_of_the_twin_lists(
    monkeypatch,
):
    monkeypatch.setattr(specs, "ENV_SPECS", dict(ENV_SPECS))
    twins_before = gymnasium_twins()
    spec = register_env(
        EnvSpec(
            "ShortPole-v0",
            None,
            50,
            50.0,
            45.0,
            "CartPole, 50-step limit, built by its own factory",
            num_actions=2,
            factory=lambda: gymnax.make("CartPole-v1"),
        )
    )
    assert spec.gymnasium_id is None
    env, params, got = make_env("ShortPole-v0")
    assert got is spec and params.max_steps_in_episode == 50
    twins = gymnasium_twins()
    assert spec not in twins and twins == twins_before
    _, lengths = jax.jit(lambda k: episode_returns(env, params, balancing_policy, k, 50, 4))(
        jax.random.PRNGKey(0)
    )
    np.testing.assert_array_equal(lengths, 50)
    with pytest.raises(EvoacError, match="already registered"):
        register_env(spec)
    assert register_env(spec, replace=True) is spec
    with pytest.raises(EvoacError, match="ShortPole-v0 has no Gymnasium twin"):
        make_gymnasium_env("ShortPole-v0")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"num_actions": None}, "needs num_actions"),
        ({"action_space": "continuous"}, "continuous action space needs action_dims"),
        ({"action_space": "box"}, "action space 'box' is not one of discrete, continuous"),
        ({"gymnax_id": None}, "gymnax_id or a factory"),
    ],
)
def test_env_spec_refuses_what_it_cannot_build(change, message):
    fields = {
        "id": "Bad-v0",
        "gymnax_id": "CartPole-v1",
        "horizon": 10,
        "threshold": 1.0,
        "solve_score": 1.0,
        "description": "",
        "num_actions": 2,
    }
    with pytest.raises(EvoacError, match=message):
        EnvSpec(**(fields | change))


def test_unknown_env_id_raises_one_line_error_listing_valid_ids():
    with pytest.raises(EvoacError) as info:
        get_env_spec("CartPole-v9")
    message = str(info.value)
    assert "CartPole-v9" in message
    assert "\n" not in message
    for env_id in ENV_SPECS:
        assert env_id in message
    with pytest.raises(EvoacError):
        make_env("Pong-v0")


def test_rollout_masks_steps_after_episode_end(cartpole):
    horizon = cartpole[2].horizon
    traj = batch_rollout(cartpole, random_policy, horizon, num_episodes=32)
    lengths = traj.valid.sum(-1)
    assert (lengths < horizon).all(), "a random policy should always fall well before 200 steps"
    steps = np.arange(horizon)
    for i, length in enumerate(lengths):
        np.testing.assert_array_equal(traj.valid[i], steps < length)
        np.testing.assert_array_equal(traj.rewards[i], (steps < length).astype(np.float32))
        # the pole fell at the last valid step: terminated there and only there
        np.testing.assert_array_equal(traj.terminated[i], steps == length - 1)
    assert not traj.truncated.any()
    np.testing.assert_array_equal((traj.terminated | traj.truncated).sum(-1), 1)
    np.testing.assert_array_equal(np.asarray(traj.length), lengths)
    np.testing.assert_array_equal(np.asarray(traj.episode_return), lengths.astype(np.float32))


def test_truncated_at_horizon_and_kept_apart_from_terminated(cartpole):
    # Scan longer than the 200-step limit: the time limit cuts, the extra steps are masked.
    traj = batch_rollout(cartpole, balancing_policy, 250, num_episodes=8)
    assert (traj.valid.sum(-1) == 200).all()
    assert not traj.terminated.any()
    expected = np.arange(250) == 199
    for i in range(8):
        np.testing.assert_array_equal(traj.truncated[i], expected)
        assert traj.rewards[i, 200:].sum() == 0
    np.testing.assert_array_equal(traj.episode_return, 200.0)


def test_mountaincar_idle_policy_is_truncated_with_return_minus_horizon():
    env_tuple = make_env("MountainCar-v0")

    def idle(obs, key):
        return jnp.int32(1)  # no push: the car never leaves the valley

    traj = batch_rollout(env_tuple, idle, 200, num_episodes=4)
    np.testing.assert_array_equal(traj.episode_return, -200.0)
    assert traj.truncated[:, -1].all() and not traj.terminated.any()


def test_episode_returns_counts_only_valid_steps(cartpole):
    env, params, spec = cartpole
    fn = jax.jit(lambda k: episode_returns(env, params, random_policy, k, spec.horizon, 16))
    returns, lengths = fn(jax.random.PRNGKey(3))
    assert returns.shape == lengths.shape == (16,)
    np.testing.assert_array_equal(np.asarray(returns), np.asarray(lengths, dtype=np.float32))
    assert int(lengths.max()) < spec.horizon


# ---- episodes taking turns on a few lanes ---------------------------------------------------


def mixed_policy(params, obs, key):
    """Action `params["high"]` where `obs @ params["w"] > 0`, else 0; random where
    `params["random"]`."""
    linear = jnp.where(obs @ params["w"] > 0, params["high"], 0)
    return jnp.where(params["random"], random_policy(obs, key), linear)


GOOD_WEIGHTS = {  # controllers that last the whole horizon (CartPole) or reach the goal
    "CartPole-v0": ([0.05, 0.1, 1.0, 0.5], 1),
    "MountainCar-v0": ([0.0, 1.0], 2),  # push the way the car moves
}


def mixed_population(num_episodes, seed, env_id="CartPole-v0"):
    """Controllers from failing at once to the good one, and random ones."""
    rng = np.random.default_rng(seed)
    good, high = GOOD_WEIGHTS[env_id]
    scale = rng.choice([0.0, 0.3, 1.0, 3.0], size=(num_episodes, 1))
    w = np.asarray(good) + scale * rng.normal(size=(num_episodes, len(good)))
    return {
        "w": jnp.asarray(w, jnp.float32),
        "random": jnp.asarray(rng.random(num_episodes) < 0.3),
        "high": jnp.full(num_episodes, high, jnp.int32),
    }


def one_at_a_time(env_tuple, params, keys, horizon):
    """Each episode alone: `rollout` with its own row of `params` and its key."""
    env, env_params, _ = env_tuple

    def one(p, k):
        traj = rollout(env, env_params, lambda obs, pk: mixed_policy(p, obs, pk), k, horizon)
        return traj.episode_return, traj.length

    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(params, keys))


@pytest.mark.parametrize(
    "env_id,num_episodes,horizon",
    [
        ("CartPole-v0", 60, 200),
        ("CartPole-v0", 5, 200),
        ("CartPole-v0", 40, 37),
        ("MountainCar-v0", 30, 200),
    ],
)
def test_queued_episodes_are_the_episodes_run_one_at_a_time(env_id, num_episodes, horizon):
    env_tuple = make_env(env_id)
    env, env_params, _ = env_tuple
    params = mixed_population(num_episodes, seed=num_episodes, env_id=env_id)
    keys = jax.random.split(jax.random.PRNGKey(1), num_episodes)
    expected_returns, expected_lengths = one_at_a_time(env_tuple, params, keys, horizon)
    run = jax.jit(
        lambda p, k: queued_episode_returns(env, env_params, mixed_policy, p, k, horizon, lanes=3)
    )
    returns, lengths = jax.tree.map(np.asarray, run(params, keys))
    np.testing.assert_array_equal(lengths, expected_lengths)
    np.testing.assert_array_equal(returns, expected_returns)
    # the check has teeth: episodes end between hand-overs, some early, some at the horizon
    assert (lengths % QUEUE_BLOCK != 0).any()
    assert (lengths == horizon).any() and (lengths < horizon).any()


def test_queued_episodes_of_a_vmapped_batch_share_one_queue_and_stay_apart(cartpole):
    env, env_params, spec = cartpole
    members, per_member = 3, 20
    params = mixed_population(members * per_member, seed=7)
    keys = jax.random.split(jax.random.PRNGKey(2), members * per_member)
    expected = one_at_a_time(cartpole, params, keys, spec.horizon)

    def split(x):
        return x.reshape(members, per_member, *x.shape[1:])

    def queue(p, k):
        return queued_episode_returns(env, env_params, mixed_policy, p, k, spec.horizon, lanes=2)

    batched = jax.jit(jax.vmap(queue))(jax.tree.map(split, params), split(keys))
    for got, want in zip(batched, expected, strict=True):
        assert got.shape == (members, per_member)
        np.testing.assert_array_equal(np.asarray(got).reshape(-1), want)
    # unbatched leaves (one policy for every member) are broadcast
    shared = jax.tree.map(lambda x: x[:per_member], params)
    returns, _ = jax.jit(jax.vmap(queue, in_axes=(None, 0)))(shared, split(keys))
    for m in range(members):
        alone = one_at_a_time(cartpole, shared, split(keys)[m], spec.horizon)[0]
        np.testing.assert_array_equal(np.asarray(returns[m]), alone)


# ---- the optimised rollouts against a plain masked scan -------------------------------------


def plain_episode(env, env_params, policy, key, horizon):
    """`(return, length)` of one episode as a plain masked `lax.scan` over the whole horizon:
    the reference the while-loop, queued and custom-vmap rollouts must equal.

    The keys are the rollouts' documented ones: reset and run keys split from `key`, the run
    key split into policy and environment keys, and step `t` folding `t` into each.
    """
    reset_key, run_key = jax.random.split(key)
    policy_key, env_key = jax.random.split(run_key)
    obs, state = env.reset_env(reset_key, env_params)

    def step(carry, t):
        obs, state, done, ret, length = carry
        action = policy(obs, jax.random.fold_in(policy_key, t))
        obs, state, reward, terminated, _ = env.step_env(
            jax.random.fold_in(env_key, t), state, action, env_params
        )
        ret = ret + jnp.where(done, 0.0, reward)
        length = length + (~done).astype(jnp.int32)
        done = done | terminated | env.is_truncated(state, env_params)
        return (obs, state, done, ret, length), None

    init = (obs, state, jnp.bool_(False), jnp.float32(0.0), jnp.int32(0))
    return jax.lax.scan(step, init, jnp.arange(horizon))[0][3:]


def plain_candidates(env_tuple, params, keys, horizon):
    """Each candidate's episode run alone (a Python loop over one jitted plain scan)."""
    env, env_params, _ = env_tuple
    one = jax.jit(
        lambda p, k: plain_episode(
            env, env_params, lambda o, pk: mixed_policy(p, o, pk), k, horizon
        )
    )
    rows = [one(jax.tree.map(lambda x, i=i: x[i], params), keys[i]) for i in range(len(keys))]
    return np.asarray([r for r, _ in rows]), np.asarray([n for _, n in rows])


@pytest.mark.parametrize(
    "env_id,num_episodes,horizon",
    [("CartPole-v0", 60, 200), ("CartPole-v0", 40, 37), ("MountainCar-v0", 30, 200)],
)
def test_queued_episode_returns_equal_each_candidate_run_alone_in_a_plain_scan(
    env_id, num_episodes, horizon
):
    env_tuple = make_env(env_id)
    env, env_params, _ = env_tuple
    params = mixed_population(num_episodes, seed=num_episodes, env_id=env_id)
    keys = jax.random.split(jax.random.PRNGKey(4), num_episodes)
    want_returns, want_lengths = plain_candidates(env_tuple, params, keys, horizon)
    run = jax.jit(
        lambda p, k: queued_episode_returns(env, env_params, mixed_policy, p, k, horizon, lanes=3)
    )
    returns, lengths = jax.tree.map(np.asarray, run(params, keys))
    np.testing.assert_array_equal(lengths, want_lengths)
    np.testing.assert_array_equal(returns, want_returns)
    assert (lengths == horizon).any() and (lengths < horizon).any()


def test_queued_episode_returns_under_vmap_and_nested_vmap_equal_a_plain_scan(cartpole):
    env, env_params, spec = cartpole
    outer, inner, per_member = 2, 2, 10
    n = outer * inner * per_member
    params = mixed_population(n, seed=11)
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    want = plain_candidates(cartpole, params, keys, spec.horizon)

    def queue(p, k):
        return queued_episode_returns(env, env_params, mixed_policy, p, k, spec.horizon, lanes=2)

    for shape, run in (
        ((outer * inner, per_member), jax.vmap(queue)),
        ((outer, inner, per_member), jax.vmap(jax.vmap(queue))),
    ):
        split = lambda x, shape=shape: x.reshape(*shape, *x.shape[1:])  # noqa: E731
        got = jax.jit(run)(jax.tree.map(split, params), split(keys))
        for g, w in zip(got, want, strict=True):
            assert g.shape == shape
            np.testing.assert_array_equal(np.asarray(g).reshape(-1), w)


@pytest.mark.parametrize("policy", [random_policy, balancing_policy])
def test_rollout_and_episode_returns_equal_a_plain_scan(cartpole, policy):
    env, env_params, _ = cartpole
    horizon, n = 230, 12  # past the 200-step limit: the balancing policy is truncated
    key = jax.random.PRNGKey(6)
    one = jax.jit(lambda k: plain_episode(env, env_params, policy, k, horizon))
    want = [one(k) for k in jax.random.split(key, n)]
    want_returns = np.asarray([r for r, _ in want])
    want_lengths = np.asarray([length for _, length in want])
    returns, lengths = jax.jit(lambda k: episode_returns(env, env_params, policy, k, horizon, n))(
        key
    )
    np.testing.assert_array_equal(lengths, want_lengths)
    np.testing.assert_array_equal(returns, want_returns)
    traj = batch_rollout(cartpole, policy, horizon, n, seed=6)
    np.testing.assert_array_equal(traj.valid.sum(-1), want_lengths)
    np.testing.assert_array_equal(traj.rewards.sum(-1), want_returns)


def test_any_lane_equals_jnp_any_over_the_lanes_it_is_vmapped_over():
    rng = np.random.default_rng(0)
    patterns = [np.zeros((3, 4), bool), np.eye(3, 4, dtype=bool)[:1].repeat(3, 0)]
    patterns += [rng.random((3, 4)) < p for p in (0.05, 0.5)]
    patterns.append(np.zeros((3, 4), bool))
    patterns[-1][2, 3] = True
    for x in map(jnp.asarray, patterns):
        for row in x:  # unbatched: the value itself
            assert bool(jax.jit(_any_lane)(row[0])) == bool(row[0])
            np.testing.assert_array_equal(jax.jit(jax.vmap(_any_lane))(row), jnp.any(row))
        np.testing.assert_array_equal(
            jax.jit(jax.vmap(jax.vmap(_any_lane)))(x), jnp.full(x.shape, jnp.any(x))
        )
        # an unbatched argument under vmap stays the value itself
        got = jax.vmap(lambda _, v=x[0, 0]: _any_lane(v))(jnp.arange(3))
        np.testing.assert_array_equal(got, x[0, 0])


@pytest.mark.parametrize("axis", [0, 1])
def test_write_row_equals_at_set_alone_and_under_vmap(axis):
    rng = np.random.default_rng(axis)
    shape, lanes = (4, 5), 3
    where = (slice(None),) * axis

    def plain(buffer, row, t):
        return buffer.at[(*where, t)].set(row)

    buffer = jnp.asarray(rng.normal(size=shape), jnp.float32)
    row = jnp.asarray(rng.normal(size=shape[:axis] + shape[axis + 1 :]), jnp.float32)
    t = jnp.int32(2)
    np.testing.assert_array_equal(jax.jit(_write_row(axis))(buffer, row, t), plain(buffer, row, t))

    batched = {
        "buffer": jnp.asarray(rng.normal(size=(lanes, *shape)), jnp.float32),
        "row": jnp.asarray(rng.normal(size=(lanes, *row.shape)), jnp.float32),
        "t": jnp.asarray([0, 3, 1], jnp.int32),
    }
    alone = {"buffer": buffer, "row": row, "t": t}
    for in_axes in itertools.product((0, None), repeat=3):
        if in_axes == (None, None, None):
            continue
        args = [batched[k] if a == 0 else alone[k] for k, a in zip(alone, in_axes, strict=True)]
        got = jax.jit(jax.vmap(_write_row(axis), in_axes))(*args)
        np.testing.assert_array_equal(got, jax.vmap(plain, in_axes)(*args))

    # nested: an outer batch around lanes that share the step counter (the rollout's case)
    nested = jnp.asarray(rng.normal(size=(2, lanes, *shape)), jnp.float32)
    rows = jnp.asarray(rng.normal(size=(2, lanes, *row.shape)), jnp.float32)
    for t_axes in ((None, None), (0, None)):
        ts = jnp.asarray([1, 3], jnp.int32) if t_axes[0] == 0 else t

        def twice(fn, t_axes=t_axes):
            return jax.vmap(jax.vmap(fn, (0, 0, t_axes[1])), (0, 0, t_axes[0]))

        got = jax.jit(twice(_write_row(axis)))(nested, rows, ts)
        np.testing.assert_array_equal(got, twice(plain)(nested, rows, ts))


# ---- parity with Gymnasium ------------------------------------------------------------------


def gymnasium_cartpole():
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    return env


def set_state(env_state, values):
    x, x_dot, theta, theta_dot = (jnp.float32(v) for v in values)
    return env_state.replace(x=x, x_dot=x_dot, theta=theta, theta_dot=theta_dot)


# Gymnasium keeps the state of these envs in `env.unwrapped.state`, an array in this order of
# the gymnax state's fields; a new env with a twin adds its line.
GYMNASIUM_STATE_FIELDS = {
    "CartPole-v1": ("x", "x_dot", "theta", "theta_dot"),
    "MountainCar-v0": ("position", "velocity"),
    "Acrobot-v1": ("joint_angle1", "joint_angle2", "velocity_1", "velocity_2"),
    "Pendulum-v1": ("theta", "theta_dot"),
    "MountainCarContinuous-v0": ("position", "velocity"),
}


def random_actions(spec, twin, rng):
    """`draw() -> (jax action, gymnasium action)`: uniform over the twin's action space."""
    if spec.action_space == "discrete":
        assert twin.action_space.n == spec.num_actions

        def draw():
            action = int(rng.integers(spec.num_actions))
            return action, action

        return draw
    space = twin.action_space
    assert space.shape == (spec.action_dims,)

    def draw():
        action = rng.uniform(space.low, space.high).astype(np.float32)
        return jnp.asarray(action), action

    return draw


@pytest.mark.parametrize("spec", gymnasium_twins(), ids=lambda spec: spec.id)
def test_reset_and_step_match_the_gymnasium_twin_from_the_same_state(spec):
    env, params, _ = make_env(spec.id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date" there
        twin = gymnasium.make(spec.gymnasium_id)
    assert twin.spec.max_episode_steps == spec.horizon
    draw = random_actions(spec, twin, np.random.default_rng(0))
    assert twin.observation_space.shape == env.observation_space(params).shape
    fields = GYMNASIUM_STATE_FIELDS[spec.gymnax_id]
    _, template = env.reset_env(jax.random.PRNGKey(0), params)

    @jax.jit
    def observe_and_step(values, action):
        state = template.replace(**{f: values[i] for i, f in enumerate(fields)})
        obs, _, reward, terminated, _ = env.step_env(jax.random.PRNGKey(0), state, action, params)
        return env.get_obs(state, params), obs, reward, terminated

    gym = twin.unwrapped
    steps = 0
    for seed in range(4):
        g_obs, _ = gym.reset(seed=seed)
        for _ in range(60):
            action, g_action = draw()
            values = jnp.asarray(np.asarray(gym.state, np.float64).ravel(), jnp.float32)
            start_obs, obs, reward, terminated = observe_and_step(values, action)
            np.testing.assert_allclose(start_obs, g_obs, rtol=1e-5, atol=1e-6)
            g_obs, g_reward, g_terminated, _, _ = gym.step(g_action)
            np.testing.assert_allclose(obs, g_obs, rtol=1e-4, atol=1e-5)
            if spec.action_space == "discrete":
                assert float(reward) == g_reward
            else:  # float32 here, float64 there
                assert float(reward) == pytest.approx(g_reward, rel=1e-5, abs=1e-5)
            assert bool(terminated) == g_terminated
            steps += 1
            if g_terminated:
                break
    twin.close()
    assert steps > 60


def test_cartpole_single_step_matches_gymnasium(cartpole):
    env, params, _ = cartpole
    rng = np.random.default_rng(0)
    # wide states, many near or past the termination bounds
    states = rng.uniform([-2.6, -3.0, -0.25, -3.5], [2.6, 3.0, 0.25, 3.5], size=(500, 4))
    actions = rng.integers(0, 2, size=500)
    states = states.astype(np.float32)
    _, template = env.reset_env(jax.random.PRNGKey(0), params)

    def step(values, action):
        obs, _, reward, terminated, _ = env.step_env(
            jax.random.PRNGKey(0), set_state(template, values), action, params
        )
        return obs, reward, terminated

    obs, rewards, terminated = jax.tree.map(np.asarray, jax.jit(jax.vmap(step))(states, actions))
    gym = gymnasium_cartpole()
    for i in range(len(states)):
        gym.state = states[i].astype(np.float64)
        gym.steps_beyond_terminated = None
        g_obs, g_reward, g_terminated, g_truncated, _ = gym.step(int(actions[i]))
        np.testing.assert_allclose(obs[i], g_obs, rtol=1e-5, atol=1e-6)
        assert bool(terminated[i]) == g_terminated
        assert not g_truncated
        # gymnax rewards depend on whether the *previous* state was terminal
        previously_terminal = abs(states[i, 0]) > 2.4 or abs(states[i, 2]) > 12 * 2 * np.pi / 360
        assert rewards[i] == (0.0 if previously_terminal else g_reward)
    assert terminated.any() and not terminated.all()


def test_cartpole_episodes_match_gymnasium_step_by_step(cartpole):
    """Free-running episodes from many start states with the same random actions."""
    env, params, _ = cartpole
    num_episodes, max_steps = 40, 200
    rng = np.random.default_rng(1)
    starts = rng.uniform(-0.05, 0.05, size=(num_episodes, 4)).astype(np.float32)
    actions = rng.integers(0, 2, size=(num_episodes, max_steps))
    _, template = env.reset_env(jax.random.PRNGKey(0), params)

    def episode(values, action_seq):
        def body(state, action):
            obs, state, reward, terminated, _ = env.step_env(
                jax.random.PRNGKey(0), state, action, params
            )
            return state, (obs, reward, terminated)

        return jax.lax.scan(body, set_state(template, values), action_seq)[1]

    obs, rewards, terminated = jax.tree.map(np.asarray, jax.jit(jax.vmap(episode))(starts, actions))
    gym = gymnasium_cartpole()
    compared = 0
    for i in range(num_episodes):
        gym.state = starts[i].astype(np.float64)
        gym.steps_beyond_terminated = None
        for t in range(max_steps):
            g_obs, g_reward, g_terminated, _, _ = gym.step(int(actions[i, t]))
            np.testing.assert_allclose(obs[i, t], g_obs, rtol=1e-4, atol=1e-5)
            assert rewards[i, t] == g_reward
            assert bool(terminated[i, t]) == g_terminated, (i, t)
            compared += 1
            if g_terminated:
                break
        assert g_terminated, "random actions should drop the pole within 200 steps"
    assert compared > 400


def test_seaborn_loads_only_when_used():
    """gymnax's start-up import of seaborn (for Pong's rendering) is put off until first use."""
    script = (
        "import sys, evoac.envs\n"
        "assert 'seaborn.relational' not in sys.modules\n"
        "import seaborn\n"
        "assert seaborn.color_palette()[0][0] > 0 and 'seaborn.relational' in sys.modules\n"
        "import seaborn as again\n"
        "assert type(again).__name__ == 'module' and again.color_palette is seaborn.color_palette\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True)
