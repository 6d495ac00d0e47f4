import json

import numpy as np
import pytest
from scipy import stats

from evoac import analysis


def test_iqm_matches_scipy_trimmed_mean():
    data = np.array([1.0, 2, 3, 4, 5, 6, 7, 100])
    assert analysis.iqm(data) == pytest.approx(stats.trim_mean(data, 0.25))
    assert analysis.iqm(data) == pytest.approx(4.5)  # middle four: 3, 4, 5, 6


def test_bootstrap_ci_matches_scipy_with_the_same_generator():
    data = np.random.default_rng(1).normal(100, 20, size=50)
    expected = stats.bootstrap(
        (data,),
        np.mean,
        confidence_level=0.95,
        n_resamples=2000,
        method="percentile",
        rng=np.random.default_rng(0),
    ).confidence_interval
    lo, hi = analysis.bootstrap_ci(data)
    assert (lo, hi) == pytest.approx((expected.low, expected.high))
    assert lo < data.mean() < hi


def test_describe_ignores_seeds_that_never_reached_and_rate_counts_them():
    values = [10, 20, None, 30, None]
    summary = analysis.describe(values)
    assert summary["mean"] == pytest.approx(20.0)
    assert summary["median"] == pytest.approx(20.0)
    assert summary["n"] == 3
    assert analysis.rate(values) == pytest.approx(0.6)
    assert analysis.describe([None, None])["mean"] is None


def test_probability_of_improvement_counts_never_as_worst_and_ties_half():
    faster = [10, 20, 30]
    slower = [40, None, 50]
    result = analysis.probability_of_improvement(faster, slower)
    assert result["p_improvement"] == pytest.approx(1.0)
    tie = analysis.probability_of_improvement([5, 5], [5, 5])
    assert tie["p_improvement"] == pytest.approx(0.5)
    mixed = analysis.probability_of_improvement([1, 4], [2, 3])
    assert mixed["p_improvement"] == pytest.approx(0.5)  # 1<2, 1<3; 4>2, 4>3


def test_probability_of_improvement_pvalue_is_mann_whitney():
    x = [1.0, 3, 5, 7, 9]
    y = [2.0, 4, 6, 8, 10, 12]
    expected = stats.mannwhitneyu(x, y, alternative="two-sided").pvalue
    assert analysis.probability_of_improvement(x, y)["p_value"] == pytest.approx(expected)


def test_mean_ci_band_is_a_t_interval_and_skips_nan():
    matrix = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, np.nan]])
    mean, lo, hi = analysis.mean_ci_band(matrix)
    assert mean == pytest.approx([3.0, 3.0])
    half = stats.t.ppf(0.975, 2) * np.std([1, 3, 5], ddof=1) / np.sqrt(3)
    assert (lo[0], hi[0]) == pytest.approx((3 - half, 3 + half))


def test_km_hand_worked_product_limit_median_and_rmst():
    # Seeds: events at 2, 3, 5, 8; two never reached, followed up to 4 and 9.
    # t=2: 6 at risk, 1 event -> S = 5/6
    # t=3: 5 at risk, 1 event -> S = 5/6 * 4/5 = 2/3
    # t=4: censored, S stays 2/3; 3 left at risk
    # t=5: 3 at risk, 1 event -> S = 2/3 * 2/3 = 4/9
    # t=8: 2 at risk, 1 event -> S = 4/9 * 1/2 = 2/9
    # t=9: censored, S stays 2/9
    times = [2, 3, None, 5, None, 8]
    curve = analysis.km_curve(times, [4, 9])
    assert curve.t == pytest.approx([0, 2, 3, 4, 5, 8, 9])
    assert curve.survival == pytest.approx([1, 5 / 6, 2 / 3, 2 / 3, 4 / 9, 2 / 9, 2 / 9])
    # Per-seed censor times give the same curve as per-None-seed ones.
    per_seed = analysis.km_curve(times, [99, 99, 4, 99, 9, 99])
    assert per_seed.survival == pytest.approx(curve.survival)
    summary = analysis.km_summary(times, [4, 9], tau=10)
    assert summary["median"] == 5.0  # first S <= 0.5
    # RMST to 10: 1*2 + 5/6*1 + 2/3*2 + 4/9*3 + 2/9*2 = 107/18
    assert summary["rmst"] == pytest.approx(107 / 18)
    assert (summary["n"], summary["events"], summary["rate"]) == (6, 4, pytest.approx(4 / 6))
    assert analysis.km_summary(times, [4, 9])["tau"] == 9.0  # default: last follow-up
    lo, hi = summary["ci95"]
    assert lo is not None and lo <= 5.0 and (hi is None or hi >= 5.0)


def test_km_without_censoring_is_the_lower_median_and_the_mean():
    rng = np.random.default_rng(3)
    for n in (5, 6, 10, 13):
        times = rng.integers(1, 100, size=n).tolist()
        summary = analysis.km_summary(times, 1000, tau=max(times) + 5)
        assert summary["median"] == sorted(times)[(n - 1) // 2]
        assert summary["rmst"] == pytest.approx(np.mean(times))
        assert summary["events"] == n and summary["rate"] == 1.0
    assert analysis.km_summary([1, 2, 3, 4], 10)["median"] == 2.0  # S(2) is exactly 0.5


def test_km_all_censored_never_reaches_the_median():
    summary = analysis.km_summary([None, None, None], [50, 80, 100])
    assert summary["median"] is None
    assert summary["ci95"] == [None, None]
    assert summary["tau"] == 100.0 and summary["rmst"] == 100.0
    assert summary["events"] == 0 and summary["rate"] == 0.0
    assert analysis.km_curve([None, None], 7).survival == pytest.approx([1, 1])
    with pytest.raises(ValueError):
        analysis.km_curve([], 10)


def test_km_summary_is_plain_json():
    summary = analysis.km_summary([2, 3, None, 5, None, 8], [4, 9])
    text = json.dumps(summary, allow_nan=False)
    assert json.loads(text) == summary
    assert all(type(v) in (float, int, type(None), list) for v in summary.values())


def test_km_band_contains_survival_and_stays_in_unit_interval():
    rng = np.random.default_rng(7)
    for n in (1, 3, 8, 30):
        raw = rng.exponential(50, size=n)
        times = [None if v > 60 else float(v) for v in raw]
        curve = analysis.km_curve(times, 60)
        assert not np.isnan(curve.lo).any() and not np.isnan(curve.hi).any()
        assert np.all((curve.lo >= 0) & (curve.hi <= 1))
        assert np.all((curve.lo <= curve.survival + 1e-12) & (curve.survival <= curve.hi + 1e-12))
        assert curve.t[0] == 0 and np.all(np.diff(curve.t) > 0)
    ends_at_zero = analysis.km_curve([1, 2, 3], 10)  # S = 0 after 3: band collapses onto 0
    assert ends_at_zero.lo[-1] == ends_at_zero.hi[-1] == 0


def test_probability_of_improvement_with_budget_matches_a_double_loop():
    rng = np.random.default_rng(11)
    budget = 60.0

    def draw(n, scale):
        values = rng.exponential(scale, size=n).round(0)
        return [None if rng.random() < 0.2 else float(v) for v in values]

    x, y = draw(9, 40), draw(7, 60)
    assert any(v is None for v in x + y) and any(v is not None and v > budget for v in x + y)
    inf = float("inf")
    a = [inf if v is None or v > budget else v for v in x]
    b = [inf if v is None or v > budget else v for v in y]
    wins = sum((u < v) + 0.5 * (u == v) for u in a for v in b)
    result = analysis.probability_of_improvement(x, y, budget=budget)
    assert result["p_improvement"] == pytest.approx(wins / (len(a) * len(b)))
    # Above the budget is 'never', so it ties with another censored seed instead of winning.
    assert analysis.probability_of_improvement([70], [None])["p_improvement"] == 1.0
    assert analysis.probability_of_improvement([70], [None], budget=60)["p_improvement"] == 0.5
    assert analysis.censor([10, None, 61, 60], 60) == [10.0, None, None, 60.0]


def test_rate_difference_is_newcombes_interval():
    from evoac.analysis import rate_difference

    # Newcombe (1998), Statistics in Medicine 17, table II, example (a): 56/70 - 48/80.
    result = rate_difference([True] * 56 + [False] * 14, [True] * 48 + [False] * 32)
    assert result["difference"] == pytest.approx(0.2)
    np.testing.assert_allclose(result["ci95"], [0.0524, 0.3339], atol=5e-4)
    every, none = rate_difference([True] * 20, [False] * 20), rate_difference([], [True])
    assert every["difference"] == 1.0 and 0.7 < every["ci95"][0] < 1.0 == every["ci95"][1]
    assert none == {"difference": None, "ci95": [None, None]}
