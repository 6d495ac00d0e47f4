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
