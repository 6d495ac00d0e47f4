"""Statistics over seeds: interquartile mean and bootstrap confidence intervals.

Seeds that never reached a threshold have no episode count; aggregates of episode counts are
over the seeds that did reach it, and the rate says how many those were.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50% (25% trimmed from each end)."""
    return float(stats.trim_mean(np.asarray(values, dtype=float), 0.25))


def bootstrap_ci(
    values: Sequence[float], statistic=np.mean, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap CI of `statistic` over `values` (scipy), NaN for fewer than 2."""
    data = np.asarray(values, dtype=float)
    if data.size < 2:
        return (float("nan"), float("nan"))
    if np.all(data == data[0]):
        return (float(data[0]), float(data[0]))
    result = stats.bootstrap(
        (data,),
        statistic,
        confidence_level=confidence,
        n_resamples=2000,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return (float(result.confidence_interval.low), float(result.confidence_interval.high))


def describe(values: Sequence[float | None]) -> dict:
    """`{mean, median, iqm, ci95, n}` of the non-null values (None where there are none)."""
    present = [float(v) for v in values if v is not None]
    if not present:
        return {"mean": None, "median": None, "iqm": None, "ci95": [None, None], "n": 0}
    lo, hi = bootstrap_ci(present)
    nan_to_none = lambda x: None if x != x else x  # noqa: E731
    return {
        "mean": float(np.mean(present)),
        "median": float(np.median(present)),
        "iqm": iqm(present),
        "ci95": [nan_to_none(lo), nan_to_none(hi)],
        "n": len(present),
    }


def rate(values: Sequence[float | None]) -> float:
    """Fraction of entries that are not None."""
    return float(np.mean([v is not None for v in values])) if len(values) else 0.0
