"""Action distributions: the categorical's fast two-action paths equal the plain softmax."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac import distributions, networks
from evoac.distributions import Categorical, two_action_log_prob_and_entropy
from evoac.envs import EvoacError, make_env


@pytest.mark.parametrize("num_actions", [2, 3])
def test_greedy_actions_are_the_argmax_of_the_logits(num_actions):
    """`Categorical.act` through `apply` or `forward` (two actions: the sign of a folded last
    layer), and the `networks` functions kept for older callers, take the most likely action,
    a tie going to action 0 as with argmax."""
    actor = networks.make_actor((32,), num_actions)
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    variables = jax.vmap(lambda k: networks.init_params(actor, k, 4))(keys)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(4), (8, 500, 4))
    expected = np.argmax(jax.vmap(actor.apply)(variables, obs), -1)
    key = jax.random.PRNGKey(0)
    dist = Categorical(num_actions)
    tied = jax.tree.map(jnp.zeros_like, jax.tree.map(lambda x: x[0], variables))
    for act in (
        lambda v, o: dist.act(actor, v, o, key, True),
        lambda v, o: dist.act(actor, v, o, key, True, networks.forward),
        lambda v, o: networks.act(actor, v, o, key, greedy=True),
        lambda v, o: networks.evaluation_action(actor, v, o, key, True),
    ):
        np.testing.assert_array_equal(jax.vmap(act)(variables, obs), expected)
        assert int(act(tied, obs[0, 0])) == 0
    assert 0 < expected.mean() < num_actions - 1 + 1e-9  # both kinds of action occur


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


@pytest.mark.parametrize("num_actions", [2, 3])
def test_batch_log_prob_and_entropy_equal_a_log_softmax_and_their_gradients(num_actions):
    """`log_prob_and_entropy_fn` (two actions: folded) gives the log-softmax's values and
    gradients over episodes x steps."""
    dist = Categorical(num_actions)
    actor = networks.make_actor((16,), num_actions, "tanh")
    variables = networks.init_params(actor, jax.random.PRNGKey(1), 4)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(2), (3, 40, 4))
    actions = jax.random.randint(jax.random.PRNGKey(3), (3, 40), 0, num_actions)
    fast = dist.log_prob_and_entropy_fn(actor)

    def plain(v, o, a):
        return dist.log_prob_and_entropy(actor.apply(v, o), a)

    pairs = zip(fast(variables, obs, actions), plain(variables, obs, actions), strict=True)
    for got, expected in pairs:
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)

    def loss(scores):
        def fn(v):
            log_prob, entropy = scores(v, obs, actions)
            return (log_prob * jnp.arange(40.0)).sum() + 0.3 * entropy.sum()

        return fn

    got = jax.jit(jax.grad(loss(fast)))(variables)
    expected = jax.jit(jax.grad(loss(plain)))(variables)
    for g, e in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-5)
    log_prob = dist.log_prob(actor.apply(variables, obs), actions)
    entropy = dist.entropy(actor.apply(variables, obs))
    np.testing.assert_allclose(log_prob, plain(variables, obs, actions)[0], rtol=1e-6)
    np.testing.assert_allclose(entropy, plain(variables, obs, actions)[1], rtol=1e-6)


def test_samples_follow_the_softmax():
    dist = Categorical(3)
    logits = jnp.array([0.5, -1.0, 1.5])
    draws = jax.vmap(lambda k: dist.sample(k, logits))(
        jax.random.split(jax.random.PRNGKey(0), 4000)
    )
    frequencies = np.bincount(np.asarray(draws), minlength=3) / 4000
    np.testing.assert_allclose(frequencies, jax.nn.softmax(logits), atol=0.03)
    assert int(dist.action(logits, jax.random.PRNGKey(0), greedy=True)) == 2


def test_numpy_actions_are_ints_and_seeded_draws_repeat():
    dist = Categorical(2)
    logits = np.array([[0.2, 0.1], [-1.0, 3.0]], np.float32)
    assert dist.numpy_action(logits[0]) == 0 and type(dist.numpy_action(logits[0])) is int
    batch = dist.numpy_action(logits)
    assert batch.dtype == np.int64 and batch.tolist() == [0, 1]
    draws = [dist.numpy_action(logits, np.random.default_rng(3)).tolist() for _ in range(2)]
    assert draws[0] == draws[1]
    np.testing.assert_allclose(dist.probabilities_numpy(logits).sum(-1), 1.0, rtol=1e-6)


def test_distribution_of_an_env_and_unsupported_spaces():
    env, env_params, _ = make_env("CartPole-v0")
    dist = distributions.for_env(env, env_params)
    assert dist == Categorical(2) and dist.out_dim == 2
    assert isinstance(dist, distributions.Distribution)

    class Box:
        shape = (1,)

    with pytest.raises(EvoacError, match="only discrete actions"):
        distributions.for_action_space(Box())
