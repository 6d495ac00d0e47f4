"""Statistics over seeds: interquartile mean, bootstrap confidence intervals, and censoring.

Seeds that never reached a threshold have no episode count; aggregates of episode counts are
over the seeds that did reach it, and the rate says how many those were. The Kaplan-Meier
functions instead count every seed: one that never got there within its budget is
right-censored at that budget (it needed more than the budget, how much more is unknown).
"""

from __future__ import annotations

import csv
import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

from evoac.errors import EvoacError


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


def rate_ci(events: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of the rate `events / n` (scipy's `binomtest`); NaN for n = 0."""
    if n == 0:
        return (float("nan"), float("nan"))
    ci = stats.binomtest(events, n).proportion_ci(confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def episodes_or_inf(values: Sequence[float | None]) -> np.ndarray:
    """Episode counts with 'never' as +inf, so rank statistics treat it as the worst."""
    return np.array([np.inf if v is None else float(v) for v in values])


def censor(values: Sequence[float | None], budget: float) -> list[float | None]:
    """`values` with those above `budget` (not reached within it) replaced by None."""
    return [None if v is None or v > budget else float(v) for v in values]


def probability_of_improvement(
    x: Sequence[float | None], y: Sequence[float | None], seed: int = 0, budget: float | None = None
) -> dict:
    """P(a seed of X needs fewer episodes than a seed of Y), ties counting half.

    'Never' counts as infinitely many episodes. With `budget`, values above it count as 'never'
    too, so both sides are censored at the same budget and two censored seeds tie (half).
    Returns the estimate, its 95% percentile bootstrap CI over seeds (scipy), and the two-sided
    Mann-Whitney U p-value.
    """
    if budget is not None:
        x, y = censor(x, budget), censor(y, budget)
    a, b = episodes_or_inf(x), episodes_or_inf(y)
    if a.size == 0 or b.size == 0:
        return {"p_improvement": None, "ci95": [None, None], "p_value": None}

    def statistic(u, v, axis=-1):
        less = (u[..., :, None] < v[..., None, :]).mean(axis=(-2, -1))
        ties = (u[..., :, None] == v[..., None, :]).mean(axis=(-2, -1))
        return less + 0.5 * ties

    estimate = float(statistic(a, b))
    if a.size < 2 or b.size < 2 or (np.all(a == a[0]) and np.all(b == b[0])):
        ci = [estimate, estimate]
    else:
        result = stats.bootstrap(
            (a, b),
            statistic,
            n_resamples=1000,
            method="percentile",
            vectorized=True,
            rng=np.random.default_rng(seed),
        )
        ci = [float(result.confidence_interval.low), float(result.confidence_interval.high)]
    if np.all(np.isinf(a)) and np.all(np.isinf(b)):
        p_value = 1.0
    else:
        p_value = float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)
    return {"p_improvement": estimate, "ci95": ci, "p_value": p_value}


def rate_difference(a: Sequence[bool], b: Sequence[bool], confidence: float = 0.95) -> dict:
    """`{difference, ci95}`: rate(a) - rate(b) of two sets of seeds' outcomes, with Newcombe's
    hybrid score interval (from the two Wilson intervals, scipy), which stays inside [-1, 1]
    and keeps its width where a rate is 0 or 1 (a bootstrap's would collapse there)."""
    if not len(a) or not len(b):
        return {"difference": None, "ci95": [None, None]}
    k_a, n_a, k_b, n_b = int(np.sum(a)), len(a), int(np.sum(b)), len(b)
    p_a, p_b = k_a / n_a, k_b / n_b
    ci_a = stats.binomtest(k_a, n_a).proportion_ci(confidence, method="wilson")
    ci_b = stats.binomtest(k_b, n_b).proportion_ci(confidence, method="wilson")
    below = np.sqrt((p_a - ci_a.low) ** 2 + (ci_b.high - p_b) ** 2)
    above = np.sqrt((ci_a.high - p_a) ** 2 + (p_b - ci_b.low) ** 2)
    return {"difference": p_a - p_b, "ci95": [float(p_a - p_b - below), float(p_a - p_b + above)]}


@dataclass(frozen=True, eq=False)
class KMCurve:
    """Kaplan-Meier survival P(T > t): `survival[i]` holds on [t[i], t[i+1]), t[0] = 0."""

    t: np.ndarray
    survival: np.ndarray
    lo: np.ndarray  # pointwise 95% band of survival
    hi: np.ndarray
    n: int
    events: int


def km_curve(times: Sequence[float | None], censor_times: Sequence[float] | float) -> KMCurve:
    """Kaplan-Meier estimate (scipy `ecdf`) from event times, None for seeds with no event.

    `censor_times` is where follow-up ended: a scalar for all seeds, one per seed, or one per
    None seed in order; it is used only for seeds with no event. The band is scipy's
    "log-log" pointwise 95% CI; where that is undefined (survival 1 before any event, 0 after
    the last) it collapses onto the survival estimate.
    """
    n = len(times)
    if n == 0:
        raise ValueError("km_curve needs at least one seed")
    missing = [i for i, v in enumerate(times) if v is None]
    if np.ndim(censor_times) == 0:
        right = [float(censor_times)] * len(missing)
    elif len(censor_times) == n:
        right = [float(censor_times[i]) for i in missing]
    elif len(censor_times) == len(missing):
        right = [float(c) for c in censor_times]
    else:
        raise ValueError(f"{len(censor_times)} censor times for {n} seeds, {len(missing)} None")
    uncensored = [float(v) for v in times if v is not None]
    if min(uncensored + right) < 0:
        raise ValueError("times must be >= 0")
    sf = stats.ecdf(stats.CensoredData(uncensored=uncensored, right=right)).sf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # undefined at S in {0, 1}: handled below
        ci = sf.confidence_interval(0.95, method="log-log")
    t, surv = sf.quantiles, sf.probabilities
    lo = np.clip(np.where(np.isnan(ci.low.probabilities), surv, ci.low.probabilities), 0, 1)
    hi = np.clip(np.where(np.isnan(ci.high.probabilities), surv, ci.high.probabilities), 0, 1)
    if t[0] > 0:
        t, surv, lo, hi = (np.insert(a, 0, v) for a, v in ((t, 0.0), (surv, 1), (lo, 1), (hi, 1)))
    return KMCurve(t, surv, lo, hi, n, len(uncensored))


def km_summary(
    times: Sequence[float | None], censor_times: Sequence[float] | float, tau: float | None = None
) -> dict:
    """`{median, ci95, rmst, tau, n, events, rate}` of the Kaplan-Meier curve (see `km_curve`).

    The median is the smallest t with survival <= 0.5 (with no censoring the lower median,
    sorted[(n - 1) // 2]); its CI is read off the band: from the first t where the lower band
    is <= 0.5 to the first where the upper band is. Each is None if not reached within
    follow-up. `rmst` is the integral of survival over [0, tau], the last value carried past
    the last observation; `tau` defaults to the largest event or censoring time.
    """
    curve = km_curve(times, censor_times)

    def first_at_or_below_half(s: np.ndarray) -> float | None:
        hit = np.flatnonzero(s <= 0.5 + 1e-12)  # a product of ratios can land a hair above 0.5
        return float(curve.t[hit[0]]) if hit.size else None

    tau = float(curve.t[-1] if tau is None else tau)
    widths = np.clip(np.minimum(np.append(curve.t[1:], np.inf), tau) - curve.t, 0, None)
    return {
        "median": first_at_or_below_half(curve.survival),
        "ci95": [first_at_or_below_half(curve.lo), first_at_or_below_half(curve.hi)],
        "rmst": float(np.sum(curve.survival * widths)),
        "tau": tau,
        "n": curve.n,
        "events": curve.events,
        "rate": curve.events / curve.n,
    }


def mean_ci_band(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column mean and a 95% t-interval over rows (seeds), ignoring NaN.

    A column with one seed gets a zero-width interval, one with none NaN throughout (computed
    from the counts, so that numpy warns about neither)."""
    valid = ~np.isnan(matrix)
    n = valid.sum(axis=0)
    filled = np.where(valid, matrix, 0.0)
    mean = np.where(n > 0, filled.sum(axis=0) / np.maximum(n, 1), np.nan)
    squares = np.where(valid, (filled - mean) ** 2, 0.0).sum(axis=0)
    sem = np.sqrt(squares / np.maximum(n - 1, 1) / np.maximum(n, 1))
    half = np.where(n > 1, stats.t.ppf(0.975, np.maximum(n - 1, 1)) * sem, 0.0)
    return mean, mean - half, mean + half


@dataclass
class RunResults:
    """A results directory as loaded from its files."""

    path: Path
    summary: dict
    config: dict
    iterations: np.ndarray  # [iterations], 1-based
    curves: dict[str, np.ndarray] = field(default_factory=dict)  # column -> [seeds, iterations]

    @property
    def algo(self) -> str:
        return self.summary["algo"]

    @property
    def episodes_axis(self) -> np.ndarray | None:
        """Cumulative training episodes at the end of each iteration, where every seed's
        iterations spent `episodes_per_iteration` each (one axis for all seeds); None where
        they varied (PPO's fixed-length rollouts end as many episodes as they happen to):
        then each seed's own count is its `train_episodes` curve."""
        shared = self.iterations * self.summary["episodes_per_iteration"]
        counted = self.curves.get("train_episodes")
        if counted is None:
            return shared
        present = ~np.isnan(counted)
        constant = np.array_equal(counted[present], np.broadcast_to(shared, counted.shape)[present])
        return shared if constant else None


def load_run(run_dir: str | Path) -> RunResults:
    """Read `summary.json`, `config.json` and `curves.csv` of a finished run."""
    path = Path(run_dir)
    try:
        summary = json.loads((path / "summary.json").read_text())
        config = json.loads((path / "config.json").read_text())
        with open(path / "curves.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
    except (OSError, json.JSONDecodeError) as err:
        raise EvoacError(f"{str(path)!r} is not a finished evoac run: {err}") from None
    seeds = summary["seeds"]
    seed_index = {seed: i for i, seed in enumerate(seeds)}
    last = max((int(r["iteration"]) for r in rows), default=0)
    columns = [c for c in (rows[0].keys() if rows else []) if c not in ("seed", "iteration")]
    curves = {c: np.full((len(seeds), last), np.nan) for c in columns}
    for row in rows:
        s, it = seed_index[int(row["seed"])], int(row["iteration"]) - 1
        for c in columns:
            if row[c] != "":
                curves[c][s, it] = float(row[c])
    return RunResults(path, summary, config, np.arange(1, last + 1), curves)
