"""Action distributions: the categorical's fast two-action paths equal the plain softmax; the
diagonal Gaussian's densities, entropies, gradients and actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from evoac import distributions, networks
from evoac.algorithms.a2c import A2C, A2CConfig
from evoac.distributions import Categorical, DiagonalGaussian, two_action_log_prob_and_entropy
from evoac.envs import make_env
from evoac.errors import EvoacError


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
        lambda v, o: distributions.act(actor, v, o, key, greedy=True),
        lambda v, o: distributions.evaluation_action(actor, v, o, key, True),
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

    class Strange:
        shape = (1,)

    with pytest.raises(EvoacError, match="only discrete and box actions"):
        distributions.for_action_space(Strange())
    env, env_params, _ = make_env("Pendulum-v1")
    dist = distributions.for_env(env, env_params)
    assert dist == DiagonalGaussian((-2.0,), (2.0,), 0.0) and dist.out_dim == 1
    assert isinstance(dist, distributions.Distribution)


def test_a_discrete_env_refuses_a_continuous_only_setting_in_one_line():
    env, env_params, _ = make_env("CartPole-v0")
    assert distributions.for_env(env, env_params, A2CConfig()) == Categorical(2)
    with pytest.raises(EvoacError, match=r"^log_std_init=-0.5 applies only to continuous") as err:
        A2C(A2CConfig(log_std_init=-0.5), env, env_params, 200)
    assert "\n" not in str(err.value)
    env, env_params, _ = make_env("Pendulum-v1")
    assert A2C(A2CConfig(log_std_init=-0.5), env, env_params, 200).distribution.log_std_init == -0.5


GAUSSIAN = DiagonalGaussian((-2.0, -1.0, 0.0), (2.0, 1.0, 3.0), -0.5)


def gaussian_outputs(key, shape=(5, 7)):
    mean_key, std_key = jax.random.split(key)
    mean = 2.0 * jax.random.normal(mean_key, (*shape, 3))
    log_std = jax.random.uniform(std_key, (3,), minval=-2.0, maxval=1.0)
    return networks.with_log_std(mean, log_std)


def test_gaussian_log_prob_and_entropy_equal_scipy_normals():
    outputs = gaussian_outputs(jax.random.PRNGKey(0))
    mean, log_std = GAUSSIAN.split(outputs)
    actions = mean + 3.0 * jax.random.normal(jax.random.PRNGKey(1), mean.shape)
    expected = jax.scipy.stats.norm.logpdf(actions, mean, jnp.exp(log_std)).sum(-1)
    log_prob, entropy = GAUSSIAN.log_prob_and_entropy(outputs, actions)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(GAUSSIAN.log_prob(outputs, actions), log_prob)
    std = np.exp(np.asarray(log_std, np.float64))
    np.testing.assert_allclose(entropy, scipy.stats.norm(0.0, std).entropy().sum(-1), rtol=1e-5)
    np.testing.assert_allclose(GAUSSIAN.entropy(outputs), entropy)
    assert entropy.shape == log_prob.shape == (5, 7)


def test_gaussian_samples_have_its_mean_and_std_and_its_mode_is_the_mean():
    outputs = gaussian_outputs(jax.random.PRNGKey(2), shape=())
    mean, log_std = GAUSSIAN.split(outputs)
    keys = jax.random.split(jax.random.PRNGKey(3), 20_000)
    samples = jax.vmap(lambda k: GAUSSIAN.sample(k, outputs))(keys)
    std = np.exp(np.asarray(log_std))
    assert (np.abs(samples.mean(0) - mean) < 4 * std / np.sqrt(20_000)).all()
    np.testing.assert_allclose(samples.std(0), std, rtol=0.03)
    np.testing.assert_array_equal(GAUSSIAN.mode(outputs), mean)
    np.testing.assert_array_equal(GAUSSIAN.action(outputs, keys[0], True), mean)
    assert (samples > np.asarray(GAUSSIAN.high)).any()  # unclipped: the env clips


@pytest.mark.parametrize("obs_norm", [False, True])
def test_gaussian_actor_batch_scores_and_gradients_equal_autodiff_of_apply(obs_norm):
    """The log-std is a trained parameter: the hand-written backward of `batch_apply` gives
    its gradient (and the layers') as autodiff through flax's `apply` does."""
    actor = networks.make_actor((16,), 3, obs_norm=obs_norm, log_std_init=-0.5)
    variables = networks.init_params(actor, jax.random.PRNGKey(0), 4)
    np.testing.assert_array_equal(variables["params"]["log_std"], -0.5)
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 9, 4))
    actions = jax.random.normal(jax.random.PRNGKey(2), (6, 9, 3))
    fast = GAUSSIAN.log_prob_and_entropy_fn(actor)

    def plain(v, o, a):
        return GAUSSIAN.log_prob_and_entropy(actor.apply(v, o), a)

    for got, want in zip(
        fast(variables, obs, actions), plain(variables, obs, actions), strict=True
    ):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)

    def loss(fn):
        return lambda v: sum(x.mean() for x in fn(v, obs, actions))

    got, want = jax.grad(loss(fast))(variables), jax.grad(loss(plain))(variables)
    assert np.abs(np.asarray(want["params"]["log_std"])).min() > 0
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        networks.forward(actor, variables, obs), actor.apply(variables, obs), rtol=1e-5, atol=1e-5
    )


def test_gaussian_acts_with_the_mean_or_a_draw_and_numpy_actions_are_clipped_floats():
    actor = networks.make_actor((16,), 3, log_std_init=0.0)
    variables = networks.init_params(actor, jax.random.PRNGKey(0), 4)
    obs = 5.0 * jax.random.normal(jax.random.PRNGKey(1), (50, 4))
    outputs = actor.apply(variables, obs)
    key = jax.random.PRNGKey(2)
    for apply in (networks.apply, networks.forward):
        greedy = GAUSSIAN.act(actor, variables, obs, key, True, apply)
        np.testing.assert_allclose(greedy, outputs[:, :3], rtol=1e-5, atol=1e-5)
    drawn = GAUSSIAN.act(actor, variables, obs, key, False)
    np.testing.assert_array_equal(drawn, GAUSSIAN.sample(key, outputs))
    host = np.asarray(outputs)
    for rng in (None, np.random.default_rng(0)):
        action = GAUSSIAN.numpy_action(host, rng)
        assert action.dtype == np.float32 and action.shape == (50, 3)
        assert (action >= GAUSSIAN.low).all() and (action <= GAUSSIAN.high).all()
    np.testing.assert_array_equal(
        GAUSSIAN.numpy_action(host), np.clip(host[:, :3], GAUSSIAN.low, GAUSSIAN.high)
    )
    one = GAUSSIAN.numpy_action(host[0], np.random.default_rng(1))
    np.testing.assert_array_equal(one, GAUSSIAN.numpy_action(host[0], np.random.default_rng(1)))
    assert one.shape == (3,)


TANH = DiagonalGaussian((-2.0,), (3.0,), 0.0, squash="tanh")


def test_a_tanh_squashed_gaussian_stays_inside_the_bounds_and_its_density_integrates_to_one():
    outputs = networks.with_log_std(jnp.array([[0.7]]), jnp.array([-0.3]))
    samples = jax.vmap(lambda k: TANH.sample(k, outputs))(
        jax.random.split(jax.random.PRNGKey(0), 5000)
    )
    assert ((samples > -2.0) & (samples < 3.0)).all()
    np.testing.assert_allclose(TANH.mode(outputs), 0.5 + 2.5 * np.tanh(0.7), rtol=1e-6)
    grid = np.linspace(-2.0, 3.0, 200_001, dtype=np.float32)[1:-1, None, None]
    density = np.exp(np.asarray(TANH.log_prob(outputs, jnp.asarray(grid)), np.float64))
    assert np.trapezoid(density[:, 0], grid[:, 0, 0]) == pytest.approx(1.0, abs=2e-3)
    # the draw's own log-prob: the pre-squash normal's less the log-Jacobian
    u = np.arctanh((np.asarray(samples[:5]) - 0.5) / 2.5)
    expected = scipy.stats.norm(0.7, np.exp(-0.3)).logpdf(u) - np.log(2.5 * (1 - np.tanh(u) ** 2))
    np.testing.assert_allclose(TANH.log_prob(outputs, samples[:5]), expected[..., 0], rtol=1e-3)
    action = TANH.numpy_action(np.asarray(outputs), np.random.default_rng(0))
    assert action.dtype == np.float32 and -2.0 < action[0, 0] < 3.0


def test_tanh_squash_is_an_option_of_continuous_envs_only():
    env, env_params, _ = make_env("Pendulum-v1")
    a2c = A2C(A2CConfig(action_squash="tanh"), env, env_params, 200)
    assert a2c.distribution.squash == "tanh"
    state, _ = jax.jit(a2c.step)(a2c.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state))
    env, env_params, _ = make_env("CartPole-v0")
    with pytest.raises(EvoacError, match="^action_squash='tanh' applies only to continuous"):
        A2C(A2CConfig(action_squash="tanh"), env, env_params, 200)
    with pytest.raises(EvoacError, match="needs finite action bounds"):
        DiagonalGaussian((-np.inf,), (1.0,), squash="tanh")


def test_gsde_samples_latent_times_a_held_matrix_and_scores_its_normal():
    from scipy.stats import norm

    from evoac.distributions import StateDependentGaussian

    dist = StateDependentGaussian((-2.0,), (2.0,), -0.5, "clip", latent_dim=3)
    rng = np.random.default_rng(0)
    mean, latent = rng.normal(size=(5, 1)), rng.normal(size=(5, 3))
    log_std = rng.normal(size=(3, 1)) * 0.3
    outputs = jnp.asarray(
        np.concatenate([mean, latent, np.broadcast_to(log_std.ravel(), (5, 3))], -1), jnp.float32
    )
    eps = rng.normal(size=(5, 3, 1))
    actions = dist.sample_with_noise(jax.random.PRNGKey(0), outputs, jnp.asarray(eps))
    want = mean + np.einsum("nl,nld->nd", latent, np.exp(log_std) * eps)
    np.testing.assert_allclose(np.asarray(actions), want, rtol=1e-5, atol=1e-5)
    std = np.sqrt((latent**2) @ np.exp(log_std) ** 2 + 1e-6)
    log_prob, entropy = dist.log_prob_and_entropy(outputs, actions)
    np.testing.assert_allclose(log_prob, norm.logpdf(want, mean, std).sum(-1), rtol=1e-4)
    np.testing.assert_allclose(entropy, norm.entropy(mean, std).sum(-1), rtol=1e-4)


def test_use_sde_is_refused_on_discrete_actions_in_one_line():
    from evoac.algorithms.registry import build_config
    from evoac.config import FieldError

    env, env_params, _ = make_env("CartPole-v1")
    with pytest.raises(FieldError, match="use_sde=True applies only to continuous action"):
        distributions.for_env(env, env_params, build_config("ppo", overrides={"use_sde": True}))
