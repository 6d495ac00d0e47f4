"""Analysis: reads results files only, never trains.

statistics  bootstrap CIs, IQM, rates with Wilson CIs, Kaplan-Meier, P(improvement),
            `RunResults` / `load_run` (a run directory's files)
survival    each seed's time to first hit and to solved, censored, in each unit
plots       learning curves, survival curves, comparisons
"""

from evoac.analysis.statistics import (
    KMCurve,
    RunResults,
    bootstrap_ci,
    censor,
    describe,
    episodes_or_inf,
    iqm,
    km_curve,
    km_summary,
    load_run,
    mean_ci_band,
    probability_of_improvement,
    rate,
    rate_ci,
    rate_difference,
)

__all__ = [
    "KMCurve",
    "RunResults",
    "bootstrap_ci",
    "censor",
    "describe",
    "episodes_or_inf",
    "iqm",
    "km_curve",
    "km_summary",
    "load_run",
    "mean_ci_band",
    "probability_of_improvement",
    "rate",
    "rate_ci",
    "rate_difference",
]
