"""PPO: GAE and the loss against plain implementations, the rollout's accounting, the
optimiser reset a hybrid asks for, learning CartPole-v1, and a run through the runner."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evoac.algorithms import algorithm
from evoac.algorithms.ppo import NO_RETURN, PPO, PPOConfig, clipped_surrogate, gae
from evoac.algorithms.registry import build_config
from evoac.envs import make_env


def make_ppo(env_id="CartPole-v1", horizon=None, **overrides):
    env, env_params, spec = make_env(env_id)
    horizon = horizon or spec.horizon
    env_params = env_params.replace(max_steps_in_episode=horizon)
    return PPO(dataclasses.replace(PPOConfig(), **overrides), env, env_params, horizon)


def gae_loop(rewards, values, next_values, terminated, truncated, gamma, lam):
    steps, envs = rewards.shape
    advantages = np.zeros((steps, envs))
    for e in range(envs):
        following = 0.0
        for t in reversed(range(steps)):
            if terminated[t, e]:
                delta = rewards[t, e] - values[t, e]
            else:
                delta = rewards[t, e] + gamma * next_values[t, e] - values[t, e]
            if terminated[t, e] or truncated[t, e]:
                following = 0.0
            following = delta + gamma * lam * following
            advantages[t, e] = following
    return advantages, advantages + values


def test_gae_matches_a_python_loop_with_terminations_truncations_and_bootstrap():
    rng = np.random.default_rng(0)
    shape = (17, 3)
    rewards, values, next_values = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    terminated = rng.random(shape) < 0.15
    truncated = rng.random(shape) < 0.15  # some steps both: the termination wins
    truncated[-1, 0] = terminated[-1, 0] = False  # the rollout's end bootstraps
    truncated[3, 1] = terminated[3, 1] = True
    assert (terminated & truncated).any() and (truncated & ~terminated).any()
    got = gae(rewards, values, next_values, terminated, truncated, 0.9, 0.8)
    want = gae_loop(rewards, values, next_values, terminated, truncated, 0.9, 0.8)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(np.asarray(g), w, rtol=1e-5, atol=1e-5)
    # lambda = 1, no ends: the discounted return plus the discounted bootstrap, minus V.
    none = np.zeros(shape, bool)
    next_values = np.concatenate([values[1:], next_values[-1:]])  # one episode runs on
    advantages, _ = gae(rewards, values, next_values, none, none, 0.9, 1.0)
    discounts = 0.9 ** np.arange(shape[0])
    mc = (discounts[:, None] * rewards).sum(0) + 0.9 ** shape[0] * next_values[-1]
    np.testing.assert_allclose(np.asarray(advantages[0]), mc - values[0], rtol=1e-4)


def plain_loss(algo, params, mb):
    """PPO's loss written out with flax's `apply` and a softmax."""
    cfg = algo.config
    logits = algo.actor.apply(params["actor"], mb["obs"])
    log_softmax = jax.nn.log_softmax(logits)
    log_probs = jnp.take_along_axis(log_softmax, mb["actions"][:, None], axis=1)[:, 0]
    entropy = -(jnp.exp(log_softmax) * log_softmax).sum(-1).mean()
    adv = mb["advantages"]
    if cfg.norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = jnp.exp(log_probs - mb["log_probs"])
    surrogate = jnp.minimum(
        adv * ratio, adv * jnp.clip(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
    )
    values = algo.critic.apply(params["critic"], mb["obs"])[:, 0]
    squared = (values - mb["returns"]) ** 2
    if cfg.clip_vloss:
        clipped = mb["values"] + jnp.clip(values - mb["values"], -cfg.clip_coef, cfg.clip_coef)
        squared = jnp.maximum(squared, (clipped - mb["returns"]) ** 2)
    return -surrogate.mean() - cfg.ent_coef * entropy + cfg.vf_coef * 0.5 * squared.mean()


@pytest.mark.parametrize(
    "env_id, options",
    [
        ("CartPole-v1", {}),  # two actions: the distribution's folded fast path
        ("Acrobot-v1", {"norm_adv": False, "clip_vloss": False, "ent_coef": 0.1}),
    ],
)
def test_loss_and_its_gradient_match_a_plain_autodiff_implementation(env_id, options):
    algo = make_ppo(env_id, **options)
    state = algo.init(jax.random.PRNGKey(0))
    params = {"actor": state.actor_params, "critic": state.critic_params}
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    n = 64
    obs = jax.random.normal(keys[0], (n, algo.obs_dim))
    actions = jax.random.randint(keys[1], (n,), 0, algo.distribution.out_dim)
    current = algo.distribution.log_prob_and_entropy(
        algo.actor.apply(params["actor"], obs), actions
    )
    values = algo.critic.apply(params["critic"], obs)[:, 0]
    mb = {
        "obs": obs,
        "actions": actions,
        # ratios well inside and outside [0.8, 1.2], so both branches of the clip are taken
        "log_probs": current[0] + 0.5 * jax.random.normal(keys[2], (n,)),
        "advantages": jax.random.normal(keys[3], (n,)),
        "returns": values + jax.random.normal(keys[4], (n,)),
        "values": values + 0.5 * jax.random.normal(keys[5], (n,)),
    }
    total, parts = algo.loss(params, mb)
    np.testing.assert_allclose(float(total), float(plain_loss(algo, params, mb)), rtol=1e-5)
    assert 0.0 < float(parts["clipfrac"]) < 1.0
    got = jax.grad(lambda p: algo.loss(p, mb)[0])(params)
    want = jax.grad(lambda p: plain_loss(algo, p, mb))(params)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-6)


def test_clipped_surrogate_takes_the_pessimistic_side():
    old = jnp.zeros(4)
    new = jnp.log(jnp.array([1.5, 1.5, 0.5, 0.5]))
    adv = jnp.array([1.0, -1.0, 1.0, -1.0])
    # ratio 1.5, A>0: clipped to 1.2; A<0: 1.5 counts; ratio 0.5, A>0: 0.5; A<0: 0.8.
    expected = -np.mean([1.2, -1.5, 0.5, -0.8])
    np.testing.assert_allclose(float(clipped_surrogate(new, old, adv, 0.2)), expected, rtol=1e-6)


def test_rollout_counts_finished_episodes_only_and_carries_the_partial_ones():
    # A 30-step limit, so that episodes end by truncation as well as by termination.
    algo = make_ppo(horizon=30, num_envs=3, num_steps=25, num_minibatches=1)
    state = algo.init(jax.random.PRNGKey(0))
    rollout, accounting = jax.jit(algo.rollout), jax.jit(algo.episode_metrics)
    running = np.zeros(3)  # CartPole pays 1 a step: an episode's return is its length
    last = np.full(3, np.nan)
    kinds = set()
    for i in range(4):
        start_obs = np.asarray(state.obs)
        state, batch = rollout(state, jax.random.PRNGKey(10 + i))
        state, metrics = accounting(state, batch)
        assert int(metrics[algorithm.TRAIN_STEPS]) == 3 * 25
        np.testing.assert_array_equal(np.asarray(batch.obs[0]), start_obs)  # no restart
        terminated, truncated = np.asarray(batch.terminated), np.asarray(batch.truncated)
        assert not (terminated & truncated).any()
        kinds |= {"terminated"} if terminated.any() else set()
        kinds |= {"truncated"} if truncated.any() else set()
        finished = []
        for t in range(25):
            running += 1
            for e in np.flatnonzero(terminated[t] | truncated[t]):
                assert running[e] <= 30
                finished.append(running[e])
                last[e], running[e] = running[e], 0
        np.testing.assert_allclose(np.asarray(state.episode_return), running)
        assert int(metrics[algorithm.TRAIN_EPISODES]) == len(finished)
        np.testing.assert_allclose(
            float(metrics[algorithm.TRAIN_RETURN_MEAN]), np.mean(finished), 1e-6
        )
        assert float(metrics[algorithm.TRAIN_RETURN_MAX]) == max(finished)
        # The observation after a step that ended an episode is its final one, not the reset.
        ended = terminated | truncated
        next_obs, obs = np.asarray(batch.next_obs), np.asarray(batch.obs)
        np.testing.assert_array_equal(next_obs[:-1][~ended[:-1]], obs[1:][~ended[:-1]])
        assert (next_obs[:-1][ended[:-1]] != obs[1:][ended[:-1]]).any(-1).all()
    assert kinds == {"terminated", "truncated"}
    np.testing.assert_array_equal(np.asarray(state.last_return), last)


def test_iterations_without_a_finished_episode_report_the_last_finished_returns():
    algo = make_ppo(num_envs=2, num_steps=4)  # CartPole-v1 never ends in 4 steps from a reset
    state = algo.init(jax.random.PRNGKey(0))
    rollout, accounting = jax.jit(algo.rollout), jax.jit(algo.episode_metrics)
    state, metrics = accounting(*rollout(state, jax.random.PRNGKey(1)))
    assert int(metrics[algorithm.TRAIN_EPISODES]) == 0
    assert (
        float(metrics[algorithm.TRAIN_RETURN_MEAN])
        == float(metrics[algorithm.TRAIN_RETURN_MAX])
        == NO_RETURN
    )
    assert np.isfinite(NO_RETURN)
    seen = False
    for i in range(40):
        before = np.asarray(state.last_return), np.asarray(state.finished_any)
        state, metrics = accounting(*rollout(state, jax.random.PRNGKey(2 + i)))
        if int(metrics[algorithm.TRAIN_EPISODES]) == 0 and before[1].any():
            previous = before[0][before[1]]
            np.testing.assert_allclose(
                float(metrics[algorithm.TRAIN_RETURN_MEAN]), previous.mean(), 1e-6
            )
            assert float(metrics[algorithm.TRAIN_RETURN_MAX]) == previous.max()
            seen = True
    assert seen


def test_ppo_is_a_learner_and_resetting_its_optimizer_keeps_the_critics_moments():
    algo = make_ppo(num_envs=2, num_steps=16, num_minibatches=2, update_epochs=1)
    assert isinstance(algo, algorithm.Learner) and algo.name == "ppo"
    assert algo.episodes_per_iteration == algo.episodes_per_update == 1
    state = algo.init(jax.random.PRNGKey(0))
    state, metrics = jax.jit(algo.step)(state, jax.random.PRNGKey(1))
    assert {algorithm.LOSSES + n for n in ("policy", "value", "entropy", "approx_kl")} <= set(
        metrics
    )
    other = algo.init(jax.random.PRNGKey(2)).actor_params
    kept = algo.with_actor(state, other)
    assert kept.opt_state is state.opt_state
    reset = algo.with_actor(state, other, reset_optimizer=True)
    adam = reset.opt_state[1][0]  # chain(clip, adam): adam's ScaleByAdamState
    old = state.opt_state[1][0]
    assert all(not np.asarray(x).any() for x in jax.tree.leaves(adam.mu["actor"]))
    critic_moments = zip(
        jax.tree.leaves(adam.mu["critic"]), jax.tree.leaves(old.mu["critic"]), strict=True
    )
    for new, before in critic_moments:
        np.testing.assert_array_equal(np.asarray(new), np.asarray(before))
    assert int(adam.count) == int(old.count)  # the learning-rate schedule goes on


def test_presets_are_cleanrls_classic_control_defaults():
    config = build_config("ppo", "cleanrl")
    assert config == build_config("ppo") == PPOConfig()
    assert (config.num_envs, config.num_steps, config.learning_rate) == (4, 128, 2.5e-4)
    assert (config.num_minibatches, config.update_epochs, config.clip_coef) == (4, 4, 0.2)
    assert (config.ent_coef, config.vf_coef, config.max_grad_norm) == (0.01, 0.5, 0.5)
    assert (config.gamma, config.gae_lambda, config.anneal_lr) == (0.99, 0.95, True)


@pytest.mark.slow
def test_ppo_learns_cartpole_v1_over_16_seeds():
    algo = make_ppo(anneal_iterations=120)

    def train(key):
        init_key, key = jax.random.split(key)
        return jax.lax.scan(algo.step, algo.init(init_key), jax.random.split(key, 120))[1]

    metrics = jax.jit(jax.vmap(train))(jax.random.split(jax.random.PRNGKey(0), 16))
    late = np.asarray(metrics[algorithm.TRAIN_RETURN_MEAN])[:, -10:].mean(1)
    # A random policy's episodes last about 22 steps.
    assert np.median(late) > 150 and (late > 60).all(), late
    np.testing.assert_array_equal(np.asarray(metrics[algorithm.TRAIN_STEPS]), 512)


def test_a_run_through_the_runner(tmp_path):
    from evoac.runner import RunConfig, train

    run = RunConfig(
        algo="ppo",
        env_id="CartPole-v1",
        num_seeds=2,
        max_episodes=20,
        eval_every=10,
        eval_episodes=3,
        early_stop=False,
    )
    summary = train(run, out=tmp_path / "run", progress=False)
    assert len(summary["per_seed"]) == 2
    assert (tmp_path / "run" / "curves.csv").exists()


def test_a_hybrid_drives_ppo_through_the_learner_members():
    from evoac.algorithms.hybrids import Composition, VanillaHybrid, VanillaSettings

    @dataclasses.dataclass(frozen=True)
    class VanillaPPOConfig(VanillaSettings, PPOConfig):
        pass

    env, env_params, spec = make_env("CartPole-v1")
    config = VanillaPPOConfig(population_size=4, num_envs=2, num_steps=32, update_epochs=1)
    algo = Composition(VanillaHybrid, PPO)(config, env, env_params, spec.horizon)

    def run(key):
        return jax.lax.scan(algo.step, algo.init(key), jax.random.split(key, 2))[1]

    metrics = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(0), 2))
    assert np.isfinite(np.asarray(metrics[algorithm.TRAIN_RETURN_MEAN])).all()
    assert "train/return_max/ppo_episode" in metrics


def test_obs_norm_folds_every_rollout_observation_into_both_networks_statistics():
    algo = make_ppo("Acrobot-v1", obs_norm=True, num_envs=2, num_steps=16, update_epochs=1)
    state = algo.init(jax.random.PRNGKey(0))
    step = jax.jit(algo.step)
    for i in range(2):
        state, _ = step(state, jax.random.PRNGKey(i))
    stats = state.actor_params["obs_norm"]
    assert float(stats["count"]) == 2 * 2 * 16
    critic_stats = state.critic_params["obs_norm"]
    for a, c in zip(jax.tree.leaves(stats), jax.tree.leaves(critic_stats), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    assert not np.allclose(np.asarray(stats["mean"]), 0.0)


def test_norm_reward_divides_by_the_running_std_of_each_envs_discounted_return():
    # Gymnasium's NormalizeReward, statistics taken in a rollout at a time: a numpy loop.
    algo = make_ppo(
        "Pendulum-v1", horizon=30, num_envs=3, num_steps=25, num_minibatches=1, norm_reward=True
    )
    state = algo.init(jax.random.PRNGKey(0))
    rollout, normalize = jax.jit(algo.rollout), jax.jit(algo.normalize_rewards)
    running, seen = np.zeros(3), []
    for i in range(3):
        state, batch = rollout(state, jax.random.PRNGKey(i))
        state, scaled = normalize(state, batch)
        rewards = np.asarray(batch.rewards, np.float64)
        ended = np.asarray(batch.terminated | batch.truncated)
        for t in range(25):
            running = running * algo.config.gamma + rewards[t]
            seen.extend(running)
            running[ended[t]] = 0.0
        np.testing.assert_allclose(np.asarray(state.discounted_return), running, rtol=1e-5)
        std = np.sqrt(np.var(seen) + 1e-8)
        np.testing.assert_allclose(np.asarray(scaled.rewards), rewards / std, rtol=1e-4)
        np.testing.assert_array_equal(np.asarray(scaled.ended_return), batch.ended_return)


def test_ppo_without_a_preset_takes_its_envs_tuned_one(tmp_path, capsys):
    from evoac import cli
    from evoac.algorithms.registry import resolve_preset

    assert build_config("ppo", env_id="Pendulum-v1") == build_config("ppo", "pendulum")
    assert build_config("ppo", env_id="CartPole-v1") == PPOConfig()
    assert resolve_preset("ppo", "cleanrl", "Pendulum-v1") == "cleanrl"  # named: kept
    assert resolve_preset("a2c", "paper", "Pendulum-v1") == "paper"
    argv = ["train", "ppo", "--env", "Pendulum-v1", "--seeds", "1", "--max-steps", "2048"]
    cli.main([*argv, "--eval-episodes", "1", "--quiet", "--out", str(tmp_path / "run")])
    assert "trained with preset pendulum, ppo's for Pendulum-v1" in capsys.readouterr().out
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["preset"] == "pendulum"


@pytest.mark.slow
def test_ppo_learns_pendulum_v1_over_16_seeds():
    from evoac.runner import RunConfig, train

    run = RunConfig(
        algo="ppo", env_id="Pendulum-v1", num_seeds=16, max_episodes=0, max_steps=60_000,
        eval_every=300, early_stop=False,
    )  # fmt: skip
    summary = train(run, progress=False)
    assert summary["preset"] == "pendulum"
    final = np.array([seed["final_eval_return"] for seed in summary["per_seed"]])
    # A random policy scores about -1200; the preset reaches about -180 by 100k steps.
    assert np.median(final) > -400 and final.min() > -900, final


def test_final_obs_is_each_envs_last_finished_episode_else_where_its_episode_got_to():
    algo = make_ppo(num_envs=3, num_steps=40)  # some envs finish an episode in 40 steps
    state = algo.init(jax.random.PRNGKey(0))
    state, batch = jax.jit(algo.rollout)(state, jax.random.PRNGKey(1))
    _, metrics = jax.jit(algo.episode_metrics)(state, batch)
    ended = np.asarray(batch.terminated | batch.truncated)
    next_obs = np.asarray(batch.next_obs)
    expected = []
    for env in range(3):
        steps = np.flatnonzero(ended[:, env])
        expected.append(next_obs[steps[-1] if steps.size else -1, env])
    np.testing.assert_array_equal(np.asarray(metrics[algorithm.EXPLORE_FINAL_OBS]), expected)
    assert ended.any(0).any() and not ended.any(0).all()  # both cases met


def test_ortho_init_gives_sb3s_orthogonal_layers_and_gains():
    from evoac import networks

    algo = make_ppo(ortho_init=True)
    state = algo.init(jax.random.PRNGKey(0))
    for params, head_gain in ((state.actor_params, 0.01), (state.critic_params, 1.0)):
        layers = params["params"]
        for name, gain in (("Dense_0", np.sqrt(2.0)), ("Dense_1", np.sqrt(2.0))):
            kernel = np.asarray(layers[name]["kernel"])  # [in, out]: orthonormal columns or rows
            gram = kernel.T @ kernel if kernel.shape[0] >= kernel.shape[1] else kernel @ kernel.T
            np.testing.assert_allclose(gram, gain**2 * np.eye(len(gram)), atol=1e-4)
        head = np.asarray(layers[networks.output_layer(algo.actor)]["kernel"])
        np.testing.assert_allclose(head.T @ head, head_gain**2 * np.eye(head.shape[1]), atol=1e-5)
        assert not np.asarray(layers["Dense_0"]["bias"]).any()
    plain = make_ppo().init(jax.random.PRNGKey(0)).actor_params["params"]["Dense_2"]["kernel"]
    assert np.abs(np.asarray(plain)).max() > 0.05  # flax's default is not SB3's 0.01 head


def test_schedules_anneal_over_the_runs_iterations_and_the_clip_range_too(tmp_path):
    from evoac.algorithms.ppo import remaining
    from evoac.config import FieldError
    from evoac.runner import RunConfig, Trainer

    with pytest.raises(FieldError, match="anneal_iterations=0 .* resolved when a run is planned"):
        make_ppo(anneal_iterations=0)
    run = RunConfig(algo="ppo", env_id="CartPole-v1", num_seeds=1, max_episodes=0, max_steps=5120)
    config = build_config("ppo", "cleanrl", {"anneal_iterations": 0, "anneal_clip": True})
    trainer = Trainer(run, config)
    assert trainer.algo_config.anneal_iterations == trainer.plan.total_iterations == 10
    cfg = trainer.algo_config
    np.testing.assert_allclose(
        [remaining(cfg, jnp.int32(i)) for i in (0, 5, 10, 12)], [1.0, 0.5, 0.0, 0.0]
    )
    # At the schedule's end the clip range is 0: every ratio moved off 1 counts as clipped
    # (all but the first minibatch's, before the first step, of 16).
    algo = make_ppo(anneal_iterations=2, anneal_clip=True, anneal_lr=False)
    state = algo.init(jax.random.PRNGKey(1))
    fractions = []
    for i in range(3):
        state, metrics = algo.step(state, jax.random.PRNGKey(i))
        fractions.append(float(metrics["losses/clipfrac"]))
    assert int(state.iteration) == 3 and fractions[2] > 0.9 > fractions[0], fractions


def test_reward_clip_bounds_the_normalised_rewards():
    clipped, free = (make_ppo(norm_reward=True, reward_clip=clip) for clip in (0.01, 0.0))
    state = free.init(jax.random.PRNGKey(0))
    state, batch = free.rollout(state, jax.random.PRNGKey(1))
    unbounded = free.normalize_rewards(state, batch)[1].rewards
    bounded = clipped.normalize_rewards(state, batch)[1].rewards
    assert float(unbounded.min()) > 0.01  # CartPole's rewards of 1, scaled
    np.testing.assert_allclose(bounded, 0.01)


@pytest.mark.parametrize("freq", [-1, 1])
def test_gsde_holds_its_noise_matrix_for_a_rollout_unless_told_to_resample(freq):
    from evoac import networks

    algo = make_ppo(
        "Pendulum-v1", use_sde=True, sde_sample_freq=freq, actor_hidden=(2,), num_steps=8,
        num_envs=2, num_minibatches=2,
    )  # fmt: skip
    state = algo.init(jax.random.PRNGKey(0))
    _, batch = algo.rollout(state, jax.random.PRNGKey(1))
    outputs = networks.apply(algo.actor, state.actor_params, batch.obs)
    mean, latent, _ = algo.distribution.split_sde(outputs)
    noise = np.asarray(batch.actions - mean)[..., 0]  # [step, env]: latent @ (std * eps)
    for env in range(2):  # 8 steps, 2 latent units: one matrix explains them all, or none
        z = np.asarray(latent[:, env])
        fit = np.linalg.lstsq(z, noise[:, env], rcond=None)[0]
        residual = np.abs(z @ fit - noise[:, env]).max()
        assert (residual < 1e-4) == (freq == -1), residual
