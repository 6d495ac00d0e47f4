"""A2C: exact returns, advantages and losses against plain Python; one update; accounting."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac import exploration, networks
from evoac.a2c import A2C, A2CConfig, discounted_returns, two_action_log_prob_and_entropy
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


@pytest.mark.parametrize(
    ("hidden", "activation", "obs_dim", "obs_norm"),
    [((32,), "relu", 4, False), ((16, 16), "tanh", 6, True), ((64,), "relu", 2, True)],
)
def test_acting_forward_equals_the_network(hidden, activation, obs_dim, obs_norm):
    """`networks.forward` (multiply-adds, used to evaluate) gives `apply`'s logits and actions."""
    actor = networks.make_actor(hidden, 3, activation, obs_norm)
    variables = networks.init_params(actor, jax.random.PRNGKey(1), obs_dim)
    if obs_norm:
        stats = {
            "count": jnp.float32(10.0),
            "mean": jnp.ones(obs_dim),
            "var": jnp.full(obs_dim, 2.0),
        }
        variables = exploration.set_obs_stats(variables, stats)
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(2), (64, obs_dim))
    expected = actor.apply(variables, obs)
    got = networks.forward(actor, variables, obs)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    greedy = networks.choose_action(got, jax.random.PRNGKey(0), greedy=True)
    np.testing.assert_array_equal(greedy, np.argmax(expected, -1))


@pytest.mark.parametrize("num_actions", [2, 3])
def test_greedy_actions_are_the_argmax_of_the_logits(num_actions):
    """`act` and `evaluation_action` (two actions: the sign of a folded last layer) take the
    most likely action, a tie going to action 0 as with argmax."""
    actor = networks.make_actor((32,), num_actions)
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    variables = jax.vmap(lambda k: networks.init_params(actor, k, 4))(keys)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(4), (8, 500, 4))
    expected = np.argmax(jax.vmap(actor.apply)(variables, obs), -1)
    key = jax.random.PRNGKey(0)
    acting = jax.vmap(lambda v, o: networks.act(actor, v, o, key, greedy=True))(variables, obs)
    evaluating = jax.vmap(lambda v, o: networks.evaluation_action(actor, v, o, key, True))
    np.testing.assert_array_equal(acting, expected)
    np.testing.assert_array_equal(evaluating(variables, obs), expected)
    assert 0 < expected.mean() < num_actions - 1 + 1e-9  # both kinds of action occur
    tied = jax.tree.map(jnp.zeros_like, jax.tree.map(lambda x: x[0], variables))
    assert int(networks.act(actor, tied, obs[0, 0], key, greedy=True)) == 0
    assert int(networks.evaluation_action(actor, tied, obs[0, 0], key, True)) == 0


@pytest.mark.parametrize(
    ("hidden", "activation", "obs_dim", "out_dim", "obs_norm"),
    [
        ((32,), "relu", 4, 2, False),  # the paper's actor: few inputs, few outputs
        ((10,), "relu", 4, 1, True),  # the paper's critic, with normalised observations
        ((16, 16), "tanh", 12, 12, True),  # wide on both sides: the dot paths
        ((3, 20), "relu", 6, 9, False),
    ],
)
def test_batch_apply_and_its_gradient_equal_flax(hidden, activation, obs_dim, out_dim, obs_norm):
    """`networks.batch_apply` (hand-written backward) gives `apply`'s outputs and gradients,
    over episodes x steps and under a vmap over learners."""
    net = networks.MLP(hidden, out_dim, activation, obs_norm)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    variables = jax.vmap(lambda k: networks.init_params(net, k, obs_dim))(keys)
    if obs_norm:
        stats = exploration.get_obs_stats(variables)
        stats = {"count": stats["count"] + 10, "mean": stats["mean"] + 0.5, "var": stats["var"] * 3}
        variables = exploration.set_obs_stats(variables, stats)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(2), (3, 2, 40, obs_dim))  # learners, eps, T
    weights = jax.random.normal(jax.random.PRNGKey(3), (3, 2, 40, out_dim))
    fast = networks.batch_apply(net)

    def loss(apply):
        return lambda v, x, w: (jnp.sin(apply(v, x)) * w).sum()  # a nonlinear cotangent

    got = jax.vmap(fast)(variables, obs)
    expected = jax.vmap(net.apply)(variables, obs)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    got_grads = jax.jit(jax.vmap(jax.grad(loss(fast))))(variables, obs, weights)
    expected_grads = jax.jit(jax.vmap(jax.grad(loss(net.apply))))(variables, obs, weights)
    assert jax.tree.structure(got_grads) == jax.tree.structure(expected_grads)
    for g, e in zip(jax.tree.leaves(got_grads), jax.tree.leaves(expected_grads), strict=True):
        np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-5)
    if obs_norm:  # no gradient reaches the statistics, as with `apply`
        assert all(not np.any(leaf) for leaf in jax.tree.leaves(got_grads[exploration.OBS_NORM]))


def test_two_action_derivatives_equal_autodiff_of_a_log_softmax():
    """The written-out derivatives of the two-action log-probability and entropy are those
    of a log-softmax over both logits, and stay finite for confident policies."""
    difference = jnp.array([-40.0, -8.0, -1.3, 0.0, 0.4, 5.0, 40.0])
    took_second = jnp.array([True, False, True, False, True, True, False])

    def log_softmax_over_both(d, took):
        log_probs = jax.nn.log_softmax(jnp.stack([jnp.zeros_like(d), d], -1))
        taken = jnp.where(took, log_probs[..., 1], log_probs[..., 0])
        return taken, -(jnp.exp(log_probs) * log_probs).sum(-1)

    for output in (0, 1):  # log pi(a|s), entropy
        got = jax.vmap(jax.grad(lambda d, a, i=output: two_action_log_prob_and_entropy(d, a)[i]))(
            difference, took_second
        )
        expected = jax.vmap(jax.grad(lambda d, a, i=output: log_softmax_over_both(d, a)[i]))(
            difference, took_second
        )
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    values = two_action_log_prob_and_entropy(difference, took_second)
    for got, expected in zip(values, log_softmax_over_both(difference, took_second), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)


def test_update_equals_an_update_through_flax_autodiff(cartpole):
    """A2C's update (through `batch_apply`, the two-action fold) takes the step plain
    autodiff of `apply` and a log-softmax over both logits takes."""
    env, params, spec = cartpole
    a2c = A2C(A2CConfig(entropy_coef=0.01, bootstrap_truncation=True), env, params, spec.horizon)
    reference = copy.copy(a2c)
    reference.actor_batch, reference.critic_batch = a2c.actor.apply, a2c.critic.apply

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


def test_param_template_has_the_shapes_of_init_params():
    actor = networks.make_actor((32,), 2, obs_norm=True)
    template = networks.param_template(actor, 4)
    params = networks.init_params(actor, jax.random.PRNGKey(0), 4)
    assert jax.tree.structure(template) == jax.tree.structure(params)
    for t, p in zip(jax.tree.leaves(template), jax.tree.leaves(params), strict=True):
        assert t.shape == p.shape and t.dtype == p.dtype and not np.any(t)
