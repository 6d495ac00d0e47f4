"""Learning: the paper's algorithms reach CartPole-200 in most seeds within the default budget."""

import pytest

from evoac.algorithms.registry import default_budget
from evoac.runner import RunConfig, train


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["a2c", "es", "es-best"])
def test_first_hit_in_90_percent_of_16_seeds(algo):
    budget = default_budget(algo, "paper")[0]
    summary = train(RunConfig(algo=algo, num_seeds=16, max_episodes=budget), progress=False)
    hits = [p["first_hit_episodes"] for p in summary["per_seed"]]
    assert sum(h is not None for h in hits) >= 0.9 * 16, hits
    assert summary["aggregate"]["first_hit_rate"] >= 0.9
    for entry in summary["per_seed"]:
        assert entry["train_episodes"] <= budget
        assert entry["train_episodes"] == entry["iterations"] * summary["episodes_per_iteration"]
        if entry["first_hit_episodes"] is not None:
            assert entry["first_hit_episodes"] <= entry["train_episodes"]


@pytest.mark.slow
@pytest.mark.parametrize(("algo", "steps"), [("a2c", 100_000), ("ars", 50_000)])
def test_rlzoo_presets_solve_cartpole_v1_in_every_one_of_4_seeds(algo, steps):
    """SB3's n-step A2C and sb3-contrib's ARS with rl-zoo's settings (a2c at a fifth of
    rl-zoo's 500k steps: 4 of 4 seeds solved by then here, and so did SB3's seed 0)."""
    from evoac.api import configure

    settings = {"env_id": "CartPole-v1", "preset": "rlzoo", "num_seeds": 4, "max_episodes": 0,
                "max_steps": steps, "eval_episodes": 20}  # fmt: skip
    run, config = configure(algo, settings)
    summary = train(run, config, progress=False)
    assert summary["aggregate"]["solved_rate"] == 1.0, summary["per_seed"]
