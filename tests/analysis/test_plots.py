"""Figures from results built in memory: bands in range, fixed colours, seed counts, survival."""

from pathlib import Path

import numpy as np
import pytest

from evoac import analysis
from evoac.analysis import plots


def _run(algo: str, seeds: int = 2, iterations: int = 120, stop: dict | None = None, **summary):
    """A RunResults of CartPole-like returns in [0, 200]; `stop` = {seed: last iteration}."""
    rng = np.random.default_rng(len(algo) + seeds)
    ramp = np.linspace(10, 190, iterations)
    returns = np.clip(ramp + rng.normal(0, 60, (seeds, iterations)), 0, 200)
    steps = np.cumsum(returns * 10 + 1, axis=1)  # 10 episodes an iteration, >= 1 step each
    evals = np.full((seeds, iterations), np.nan)
    evals[:, ::10] = returns[:, ::10]
    curves = {"return_mean": returns, "train_steps": steps, "eval_return_mean": evals}
    for seed, last in (stop or {}).items():
        for values in curves.values():
            values[seed, last:] = np.nan
    info = {
        "algo": algo,
        "env": "CartPole-v0",
        "preset": "paper",
        "threshold": 195.0,
        "solve_score": 195.0,
        "seeds": list(range(seeds)),
        "per_seed": [{"first_hit_episodes": 100.0 * (s + 1)} for s in range(seeds - 1)]
        + [{"first_hit_episodes": None}],
        "aggregate": {"first_hit_rate": (seeds - 1) / seeds},
        "episodes_per_iteration": 10,
        **summary,
    }
    return analysis.RunResults(Path("."), info, {}, np.arange(1, iterations + 1), curves)


def _png(path: Path) -> None:
    assert path.exists() and path.stat().st_size > 5_000


def test_two_seed_band_stays_inside_the_returns(tmp_path):
    run = _run("a2c", seeds=2)
    smoothed = plots.smooth(run.curves["return_mean"], 2)
    t_lo, t_hi = analysis.mean_ci_band(smoothed)[1:]
    assert t_lo.min() < 0 or t_hi.max() > 200  # the bare t-interval does leave the range
    mean, lo, hi, n = plots.seed_band(smoothed)
    assert np.all(lo >= 0) and np.all(hi <= 200) and np.all((lo <= mean) & (mean <= hi))
    assert np.all(n == 2)
    for x in ("episodes", "iterations", "steps"):
        _png(plots.learning_curve(run, tmp_path / f"curve-{x}.png", x))


def test_colours_follow_the_algorithm_not_the_order(tmp_path):
    first = [plots.run_style(_run(a))["color"] for a in ("es", "a2c")]
    second = [plots.run_style(_run(a))["color"] for a in ("a2c", "es")]
    assert first == second[::-1] and first[0] != first[1]
    assert plots.run_style(_run("es"))["color"] == plots.ALGO_COLOURS["es"]
    # An unlisted name gets the same fallback every time (crc32, not the salted hash()).
    assert plots.style("my-algo")["color"] == plots.style("my-algo")["color"]
    assert plots.style("my-algo")["color"] in plots.FALLBACK_COLOURS
    greedy, sampled = (plots.run_style(_run("es", variant=v)) for v in ("greedy", "sampled"))
    assert (greedy["linestyle"], sampled["linestyle"]) == ("-", "--")
    assert plots.run_label(_run("es", variant="greedy")) == "es (paper, greedy)"
    assert plots.run_label(_run("es")) == "es (paper)"  # older runs: no variant
    paper, tuned = (plots.run_style(_run("a2c", preset=p)) for p in ("paper", "tuned"))
    assert paper != tuned
    same = plots._distinct([plots.style("a2c", "", "p1"), plots.style("a2c", "", "p1")])
    assert same[0] != same[1]
    runs = [_run("es", variant="sampled"), _run("a2c", stop={1: 60}), _run("a2c", preset="tuned")]
    for x in ("episodes", "iterations", "steps"):
        _png(plots.comparison(runs, tmp_path / f"comparison-{x}.png", x))
    _png(plots.first_hit_distribution(runs, tmp_path / "first-hit.png"))
    with pytest.raises(ValueError, match="steps"):
        plots.comparison(runs, tmp_path / "bad.png", "seconds")


def test_seed_count_shown_changes_when_seeds_stop():
    run = _run("a2c", seeds=4, stop={0: 30, 1: 60, 2: 90})
    for x in ("iterations", "steps"):
        _, values, _ = plots._smoothed_returns(run, x)
        assert plots.seeds_text(plots.seed_band(values)[3]) == "4 → 1 seeds"
    assert plots.seeds_text(plots.seed_band(_run("a2c", seeds=4).curves["return_mean"])[3]) == (
        "4 seeds"
    )


def test_survival_renders_with_an_all_censored_series(tmp_path):
    some = analysis.km_curve([50.0, 120.0, None, 300.0], 400.0)
    never = analysis.km_curve([None, None, None], 400.0)
    series = [
        plots.SurvivalSeries("a2c (paper)", "a2c", "", "paper", some, some, 4),
        plots.SurvivalSeries("es (paper, sampled)", "es", "sampled", "paper", never, None, 3),
    ]
    for log_x in (True, False):
        path = tmp_path / f"survival-{log_x}.png"
        _png(plots.survival(series, path, "training episodes", log_x, title="CartPole-v0"))


def test_episodes_that_vary_per_iteration_are_each_seeds_own_axis(tmp_path):
    constant = _run("a2c")
    constant.curves["train_episodes"] = np.cumsum(np.full((2, 120), 10.0), axis=1)
    np.testing.assert_array_equal(constant.episodes_axis, constant.iterations * 10)
    # PPO's rollouts end as many episodes as they happen to: seed 1 ends none at first.
    varying = _run("eppo")
    varying.curves["train_episodes"] = np.cumsum([[3.0] * 120, [0.0] * 20 + [5.0] * 100], axis=1)
    assert varying.episodes_axis is None
    xs, values = plots._on_x(varying, varying.curves["return_mean"], "episodes")
    assert xs[0] == 0 and xs[-1] == 500
    assert np.isnan(values[0, xs > 360]).all() and not np.isnan(values[1, xs > 360]).any()
    _png(plots.comparison([constant, varying], tmp_path / "episodes.png", "episodes"))


def test_iterations_before_any_episode_finished_are_not_drawn():
    run = _run("ppo")
    run.curves["return_mean"][:, :8] = np.finfo(np.float32).min  # PPO's "none finished yet"
    _, values, _ = plots._smoothed_returns(run, "steps")
    drawn = values[~np.isnan(values)]
    assert drawn.size and drawn.min() >= 0.0  # CartPole-like returns only, no -3.4e38
