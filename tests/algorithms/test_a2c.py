"""A2C: exact returns, advantages and losses against plain Python; one update; accounting."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac.algorithms.a2c import A2C, A2CConfig, discounted_returns
from evoac.envs import Trajectory


def returns_loop(rewards, terminated, truncated, gamma, bootstrap=None):
    """The textbook backward loop, one step at a time."""
    out = np.zeros(len(rewards))
    g = 0.0
    for t in reversed(range(len(rewards))):
        if terminated[t]:
            g = rewards[t]
        elif truncated[t]:
            g = rewards[t] + (gamma * bootstrap[t] if bootstrap is not None else 0.0)
        else:
            g = rewards[t] + gamma * g
        out[t] = g
    return out


def padded_episode(rng, horizon, length, end):
    """Random rewards for `length` steps, zero padding after; `end` marks the last step."""
    rewards = np.zeros(horizon, np.float32)
    rewards[:length] = rng.normal(size=length)
    terminated = np.zeros(horizon, bool)
    truncated = np.zeros(horizon, bool)
    {"terminated": terminated, "truncated": truncated}[end][length - 1] = True
    return rewards, terminated, truncated


@pytest.mark.parametrize(
    ("length", "end", "bootstrap"),
    [
        (7, "terminated", False),  # termination in the middle of a padded array
        (7, "terminated", True),  # bootstrap values are ignored at a termination
        (20, "truncated", False),  # time limit at the last step, Monte-Carlo return
        (20, "truncated", True),  # time limit at the last step, gamma * V(s_T) added
        (12, "truncated", True),  # time limit in the middle of a padded array
    ],
)
def test_discounted_returns_equal_python_loop(length, end, bootstrap):
    rng = np.random.default_rng(length)
    gamma = 0.9
    rewards, terminated, truncated = padded_episode(rng, 20, length, end)
    values = rng.normal(size=20).astype(np.float32) if bootstrap else None
    got = discounted_returns(
        jnp.asarray(rewards),
        jnp.asarray(terminated),
        jnp.asarray(truncated),
        gamma,
        None if values is None else jnp.asarray(values),
    )
    expected = returns_loop(rewards, terminated, truncated, gamma, values)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got)[length:], 0.0)
    if end == "truncated" and bootstrap:
        without = returns_loop(rewards, terminated, truncated, gamma)
        assert not np.allclose(expected, without)


def test_discounted_returns_of_ones_is_geometric_sum():
    ones = jnp.ones(5)
    done = jnp.array([False, False, False, False, True])
    got = discounted_returns(ones, done, jnp.zeros(5, bool), 0.5)
    np.testing.assert_allclose(np.asarray(got), [1.9375, 1.875, 1.75, 1.5, 1.0])


def mlp_numpy(params, x):
    """Forward pass of an evoac MLP (ReLU hidden layers, linear output) in numpy."""
    layers = params["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    for i, name in enumerate(names):
        x = x @ np.asarray(layers[name]["kernel"]) + np.asarray(layers[name]["bias"])
        if i < len(names) - 1:
            x = np.maximum(x, 0.0)
    return x


def random_batch(rng, num_episodes, horizon, obs_dim, lengths, truncate_last):
    obs = rng.normal(size=(num_episodes, horizon, obs_dim)).astype(np.float32)
    next_obs = rng.normal(size=(num_episodes, horizon, obs_dim)).astype(np.float32)
    valid = np.arange(horizon)[None] < np.asarray(lengths)[:, None]
    rewards = rng.normal(size=(num_episodes, horizon)).astype(np.float32) * valid
    terminated = np.zeros((num_episodes, horizon), bool)
    truncated = np.zeros((num_episodes, horizon), bool)
    for i, length in enumerate(lengths):
        (truncated if truncate_last[i] else terminated)[i, length - 1] = True
    actions = rng.integers(0, 2, size=(num_episodes, horizon)).astype(np.int32)
    return Trajectory(
        *map(jnp.asarray, (obs, actions, rewards, valid, terminated, truncated, next_obs))
    )


@pytest.mark.parametrize("bootstrap_truncation", [False, True])
def test_losses_use_advantage_return_minus_value(cartpole, bootstrap_truncation):
    env, params, spec = cartpole
    config = A2CConfig(gamma=0.95, bootstrap_truncation=bootstrap_truncation)
    a2c = A2C(config, env, params, spec.horizon)
    state = jax.jit(a2c.init)(jax.random.PRNGKey(1))
    rng = np.random.default_rng(2)
    lengths = [3, 9, 6]
    batch = random_batch(rng, 3, 9, a2c.obs_dim, lengths, truncate_last=[False, True, True])
    b = jax.tree.map(np.asarray, batch)

    values = mlp_numpy(state.critic_params, b.obs)[..., 0]
    next_values = mlp_numpy(state.critic_params, b.next_obs)[..., 0]
    returns = np.stack(
        [
            returns_loop(
                b.rewards[i],
                b.terminated[i],
                b.truncated[i],
                config.gamma,
                next_values[i] if bootstrap_truncation else None,
            )
            for i in range(3)
        ]
    )
    advantages = returns - values
    logits = mlp_numpy(state.actor_params, b.obs)
    log_probs = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    taken = np.take_along_axis(log_probs, b.actions[..., None], -1)[..., 0]
    mask = b.valid
    count = mask.sum()
    policy_loss = -(taken * advantages)[mask].sum() / count
    value_loss = ((returns - values) ** 2)[mask].sum() / count
    entropy = -(np.exp(log_probs) * log_probs).sum(-1)[mask].sum() / count

    actor_loss, critic_loss, (got_policy, got_value, got_entropy) = jax.jit(a2c.losses)(
        state.actor_params, state.critic_params, batch
    )
    np.testing.assert_allclose(float(got_policy), policy_loss, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(got_value), value_loss, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(got_entropy), entropy, rtol=1e-4)
    np.testing.assert_allclose(float(actor_loss), policy_loss, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(critic_loss), config.value_coef * value_loss, rtol=1e-4)


def test_update_changes_actor_and_critic_and_lowers_losses(cartpole):
    env, params, spec = cartpole
    a2c = A2C(A2CConfig(actor_lr=1e-3, critic_lr=1e-3), env, params, spec.horizon)
    state = jax.jit(a2c.init)(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = random_batch(rng, 2, 30, a2c.obs_dim, [30, 12], truncate_last=[True, False])
    new_state, metrics = jax.jit(a2c.update)(state, batch)
    for name in ("actor_params", "critic_params"):
        old, new = getattr(state, name), getattr(new_state, name)
        changed = jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.any(a != b)), old, new))
        assert all(changed), name
    assert all(np.isfinite(float(v)) for v in metrics.values())
    losses = jax.jit(a2c.losses)
    before = losses(state.actor_params, state.critic_params, batch)
    after = losses(new_state.actor_params, new_state.critic_params, batch)
    assert float(after[0]) < float(before[0])  # a small step descends the policy loss
    assert float(after[1]) < float(before[1])  # and the value loss on the same batch


def test_step_counts_episodes_per_update_and_valid_steps(cartpole):
    env, params, spec = cartpole
    config = A2CConfig(episodes_per_update=3)
    a2c = A2C(config, env, params, spec.horizon)
    assert a2c.episodes_per_iteration == 3
    state = jax.jit(a2c.init)(jax.random.PRNGKey(0))

    @jax.jit
    def step_and_batch(state, key):  # one compile for both
        return a2c.step(state, key)[1], a2c.sample_episodes(state.actor_params, key, 3)

    metrics, batch = step_and_batch(state, jax.random.PRNGKey(5))
    valid_steps = int(batch.valid.sum())
    assert int(metrics["train/episodes"]) == 3
    assert int(metrics["train/steps"]) == valid_steps
    assert valid_steps < 3 * spec.horizon  # the untrained policy falls: padding exists
    # CartPole pays 1 per valid step, so the returns count the same steps
    assert float(metrics["train/return_mean"]) * 3 == pytest.approx(valid_steps)
    assert float(metrics["train/return_max"]) == float(batch.episode_return.max())


def test_config_is_frozen_and_has_paper_defaults():
    config = A2CConfig()
    assert config.critic_hidden == (10,)
    assert config.bootstrap_truncation is False
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.gamma = 0.5  # type: ignore[misc]


def test_update_equals_an_update_through_flax_autodiff(cartpole):
    """A2C's update (through `batch_apply`, the two-action fold) takes the step plain
    autodiff of `apply` and a log-softmax over both logits takes."""
    env, params, spec = cartpole
    a2c = A2C(A2CConfig(entropy_coef=0.01, bootstrap_truncation=True), env, params, spec.horizon)
    reference = copy.copy(a2c)
    reference.critic_batch = a2c.critic.apply

    def log_softmax_over_both(actor_params, obs, actions):
        log_probs = jax.nn.log_softmax(a2c.actor.apply(actor_params, obs))
        taken = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
        return taken, -(jnp.exp(log_probs) * log_probs).sum(-1)

    reference.log_prob_and_entropy = log_softmax_over_both
    state = jax.jit(a2c.init)(jax.random.PRNGKey(4))
    rng = np.random.default_rng(5)
    batch = random_batch(rng, 2, 30, a2c.obs_dim, [30, 17], truncate_last=[True, False])
    got, got_metrics = jax.jit(a2c.update)(state, batch)
    expected, expected_metrics = jax.jit(reference.update)(state, batch)
    for g, e in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(g, e, rtol=1e-5, atol=1e-6)
    for name, value in expected_metrics.items():
        np.testing.assert_allclose(got_metrics[name], value, rtol=1e-5, atol=1e-6)


def nstep_a2c(env_id="CartPole-v1", **overrides):
    from evoac.envs import make_env

    env, env_params, spec = make_env(env_id)
    config = dataclasses.replace(A2CConfig(), mode="nstep", num_envs=3, num_steps=4, **overrides)
    return A2C(config, env, env_params, spec.horizon)


def test_nstep_a2c_loss_and_gradient_are_sb3s_on_a_rollout():
    from evoac import networks
    from evoac.algorithms.a2c import NStepA2C
    from evoac.algorithms.ppo import gae

    algo = nstep_a2c(entropy_coef=0.01, value_coef=0.5, gae_lambda=0.9)
    assert isinstance(algo, NStepA2C) and algo.steps_per_iteration == 12
    state = algo.init(jax.random.PRNGKey(0))
    _, batch = algo.rollout(state, jax.random.PRNGKey(1))
    params = {"actor": state.actor_params, "critic": state.critic_params}

    def sb3_loss(params):  # SB3's A2C.train on the flattened rollout, through flax's autodiff
        critic = lambda x: algo.critic.apply(params["critic"], x)[..., 0]  # noqa: E731
        values = jax.lax.stop_gradient(critic(batch.obs))
        next_values = jax.lax.stop_gradient(critic(batch.next_obs))
        adv, returns = gae(
            batch.rewards, values, next_values, batch.terminated, batch.truncated, 0.99, 0.9
        )
        logits = algo.actor.apply(params["actor"], batch.obs)
        log_p = jax.nn.log_softmax(logits)
        taken = jnp.take_along_axis(log_p, batch.actions[..., None], -1)[..., 0]
        entropy = -(jnp.exp(log_p) * log_p).sum(-1).mean()
        value_loss = ((returns - critic(batch.obs)) ** 2).mean()
        return -(adv * taken).mean() + 0.5 * value_loss - 0.01 * entropy

    values = networks.batch_apply(algo.critic)(state.critic_params, batch.obs)[..., 0]
    next_values = networks.batch_apply(algo.critic)(state.critic_params, batch.next_obs)[..., 0]
    adv, returns = gae(
        batch.rewards, values, next_values, batch.terminated, batch.truncated, 0.99, 0.9
    )
    flat = lambda x: x.reshape(12, *x.shape[2:])  # noqa: E731
    minibatch = {"obs": flat(batch.obs), "actions": flat(batch.actions),
                 "advantages": flat(adv), "returns": flat(returns)}  # fmt: skip
    total = algo.loss(params, minibatch)[0]
    np.testing.assert_allclose(total, sb3_loss(params), rtol=1e-5)
    got = jax.grad(lambda p: algo.loss(p, minibatch)[0])(params)
    want = jax.grad(sb3_loss)(params)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-6)


def test_rmsprop_is_torchs_with_eps_outside_the_root():
    from evoac.algorithms.a2c import rmsprop

    config = A2CConfig(optimizer="rmsprop", rmsprop_alpha=0.9, rmsprop_eps=0.1)
    opt = rmsprop(0.5, config)
    params = jnp.zeros(3)
    state = opt.init(params)
    square, want = np.zeros(3), np.zeros(3)
    for g in ([1.0, -2.0, 0.5], [0.3, 0.1, -1.0]):
        updates, state = opt.update(jnp.asarray(g), state, params)
        params = params + updates
        square = 0.9 * square + 0.1 * np.square(g)
        want = want - 0.5 * np.asarray(g) / (np.sqrt(square) + 0.1)
    np.testing.assert_allclose(params, want, rtol=1e-6)


def test_settings_the_mode_or_optimiser_would_ignore_are_refused_in_one_line():
    from evoac.config import FieldError
    from evoac.envs import make_env

    env, env_params, spec = make_env("CartPole-v1")
    cases = [
        ({"num_envs": 4}, "num_envs=4 applies only to mode=nstep"),
        ({"mode": "nstep", "critic_lr": 0.03}, "critic_lr=0.03 applies only to mode=episodic"),
        ({"rmsprop_eps": 0.1}, "rmsprop_eps=0.1 applies only to optimizer=rmsprop"),
    ]
    for overrides, message in cases:
        with pytest.raises(FieldError, match=message):
            A2C(dataclasses.replace(A2CConfig(), **overrides), env, env_params, spec.horizon)


def test_the_hybrids_drive_an_nstep_a2c_learner():
    from evoac.algorithms.registry import build_config, get_entry
    from evoac.envs import make_env

    env, env_params, spec = make_env("CartPole-v1")
    for algo in ("vanilla-ea2c", "ea2c"):
        overrides = {"mode": "nstep", "num_envs": 2, "num_steps": 5, "population_size": 4}
        config = build_config(algo, "paper", overrides)
        hybrid = get_entry(algo).build(config, env, env_params, spec.horizon)
        state, metrics = jax.jit(hybrid.step)(
            hybrid.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1)
        )
        assert int(metrics["train/steps"]) > 0, algo
