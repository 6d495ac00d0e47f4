"""The MLPs: the fast forward (multiply-adds) and batch passes (hand-written backward) agree
with flax's `apply`; templates have the shapes of the initialised parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac import exploration, networks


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
    np.testing.assert_array_equal(np.argmax(got, -1), np.argmax(expected, -1))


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


def test_param_template_has_the_shapes_of_init_params():
    actor = networks.make_actor((32,), 2, obs_norm=True)
    template = networks.param_template(actor, 4)
    params = networks.init_params(actor, jax.random.PRNGKey(0), 4)
    assert jax.tree.structure(template) == jax.tree.structure(params)
    for t, p in zip(jax.tree.leaves(template), jax.tree.leaves(params), strict=True):
        assert t.shape == p.shape and t.dtype == p.dtype and not np.any(t)


def test_torch_init_draws_weights_and_biases_as_torch_linear_does():
    """`torch_init`: every layer's weights and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as
    torch's nn.Linear (sb3-contrib's ARS starts there); flax's default has zero biases."""
    hidden, obs_dim = (256,), 64
    torch_like = networks.make_actor(hidden, 32, "relu", torch_init=True)
    variables = networks.init_params(torch_like, jax.random.PRNGKey(0), obs_dim)["params"]
    for name, fan_in in (("Dense_0", obs_dim), ("Dense_1", hidden[0])):
        bound = 1.0 / np.sqrt(fan_in)
        for part in ("kernel", "bias"):
            x = np.asarray(variables[name][part])
            assert np.abs(x).max() <= bound
            assert np.std(x) == pytest.approx(bound / np.sqrt(3.0), rel=0.15)  # uniform's std
    flax_default = networks.init_params(
        networks.make_actor(hidden, 32, "relu"), jax.random.PRNGKey(0), obs_dim
    )["params"]
    assert not np.asarray(flax_default["Dense_0"]["bias"]).any()
