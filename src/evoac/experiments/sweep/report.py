"""A sweep's results, read from its trials' results files only: sweep.csv (a row per trial),
best.md (configurations ranked, seed blocks pooled) and figures (Kaplan-Meier, per env)."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evoac import analysis
from evoac.analysis import RunResults, plots, survival
from evoac.analysis.survival import MEASURES, UNITS
from evoac.errors import EvoacError
from evoac.experiments.sweep.executors import trial_dir
from evoac.experiments.sweep.spec import Trial
from evoac.runner import atomic_write, prepare_out_dir
from evoac.runner.plan import describe_seeds

RANK_METRICS = (
    *(f"{measure}_{unit}" for measure in MEASURES for unit in UNITS),
    *(f"{measure}_rate" for measure in MEASURES),
)
"""`--rank-by`: MEASURE_UNIT ranks by the Kaplan-Meier median (fewer is better), MEASURE_rate
by the share of seeds that got there (more is better)."""
DEFAULT_RANK_BY = "solved_episodes"
FIGURE_CONFIGS = 8
"""Configurations drawn per figure: the best ranked."""
STAT_COLUMNS = tuple(
    column
    for measure in MEASURES
    for column in (
        *(
            f"{measure}_{unit}_{stat}"
            for unit in UNITS
            for stat in ("km_median", "km_ci95_lo", "km_ci95_hi", "rmst")
        ),
        f"{measure}_rate",
        f"{measure}_rate_ci95_lo",
        f"{measure}_rate_ci95_hi",
    )
)


def check_rank_by(metric: str) -> str:
    if metric not in RANK_METRICS:
        raise EvoacError(
            f"--rank-by {metric!r} is not allowed; expected one of {', '.join(RANK_METRICS)}"
        )
    return metric


def statistics(runs: Sequence[RunResults]) -> dict[str, Any]:
    """KM median, its 95% CI and the restricted mean of each measure in each unit, and each
    measure's rate with its Wilson 95% CI, over the seeds of `runs` pooled (a
    configuration's seed blocks), each censored where it stopped, cut at the smallest budget."""
    row: dict[str, Any] = {}
    for measure in MEASURES:
        for unit in UNITS:
            times = [survival.times(run, measure, unit) for run in runs]
            events = [e for t in times for e in t.events]
            censored_at = [c for t in times for c in t.censored_at]
            budget = min(t.budget for t in times)
            km = analysis.km_summary(events, censored_at, tau=budget)
            row[f"budget_{unit}"] = budget
            row[f"{measure}_{unit}_km_median"] = km["median"]
            row[f"{measure}_{unit}_km_ci95_lo"], row[f"{measure}_{unit}_km_ci95_hi"] = km["ci95"]
            row[f"{measure}_{unit}_rmst"] = km["rmst"]
            if unit == "episodes":
                low, high = analysis.rate_ci(km["events"], km["n"])
                row |= {f"{measure}_rate": km["rate"]}
                row |= {f"{measure}_rate_ci95_lo": low, f"{measure}_rate_ci95_hi": high}
    return row


def _point_columns(trials: Sequence[Trial]) -> list[str]:
    columns: dict[str, None] = {}
    for trial in trials:
        columns |= dict.fromkeys(trial.point)
    return list(columns)


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    return json.dumps(value) if isinstance(value, list | tuple | dict) else value


def trial_rows(trials: Sequence[Trial], runs: dict[str, RunResults]) -> list[dict[str, Any]]:
    """A row per finished trial: its settings, then `statistics` of its seeds."""
    rows = []
    for trial in trials:
        if trial.name not in runs:
            continue
        run = runs[trial.name]
        rows.append(
            {
                "trial": trial.name,
                "algo": trial.algo,
                "env": trial.env,
                "preset": run.summary.get("preset", trial.preset),
                "seeds": describe_seeds(trial.seeds),
                "num_seeds": len(trial.seeds),
                **{f: trial.point.get(f) for f in _point_columns(trials)},
                **statistics([run]),
                "wall_time_s": run.summary["wall_time_s"],
            }
        )
    return rows


def sweep_csv(trials: Sequence[Trial], runs: dict[str, RunResults]) -> str:
    rows = trial_rows(trials, runs)
    head = ["trial", "algo", "env", "preset", "seeds", "num_seeds", *_point_columns(trials)]
    budgets = [f"budget_{unit}" for unit in UNITS]
    columns = [*head, *budgets, *STAT_COLUMNS, "wall_time_s"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(row[k]) for k in columns})
    return buffer.getvalue()


def configuration_label(trial: Trial) -> str:
    """'a2c (paper) actor_lr=0.01, gamma=0.9': what sets a configuration apart."""
    shown = ", ".join(f"{k}={_shown(v)}" for k, v in trial.point.items())
    return f"{trial.algo} ({trial.preset})" + (f" {shown}" if shown else "")


def _shown(value: Any) -> str:
    if isinstance(value, list | tuple):
        return ",".join(map(str, value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def configurations(trials: Sequence[Trial]) -> dict[tuple, list[Trial]]:
    """The trials of each configuration (all but the seeds alike), in the sweep's order."""
    groups: dict[tuple, list[Trial]] = {}
    for trial in trials:
        key = (
            trial.algo,
            trial.env,
            trial.preset,
            json.dumps(dict(trial.overrides), sort_keys=True),
        )
        groups.setdefault(key + (json.dumps(dict(trial.run), sort_keys=True),), []).append(trial)
    return groups


def _interval(stats: dict, metric: str) -> tuple[float, float, float]:
    """(value, low, high) of `metric` with 'not reached' as infinity; rates negated, so that
    lower is better for every metric."""
    if metric.endswith("_rate"):
        return (-stats[metric], -stats[f"{metric}_ci95_hi"], -stats[f"{metric}_ci95_lo"])
    inf = lambda v: math.inf if v is None else v  # noqa: E731
    prefix = f"{metric}_km"
    return (
        inf(stats[f"{prefix}_median"]),
        inf(stats[f"{prefix}_ci95_lo"]),
        inf(stats[f"{prefix}_ci95_hi"]),
    )


def rank(entries: list[dict], metric: str) -> list[dict]:
    """`entries` (each with `stats`) best first by `metric`; ties by restricted mean (KM) or
    by episodes to solved (rates). Each gets `overlaps`: whether its CI meets the best's."""
    measure = metric.rsplit("_", 1)[0] if metric.endswith("_rate") else metric
    tie = f"{measure}_rmst" if not metric.endswith("_rate") else "solved_episodes_rmst"
    ranked = sorted(entries, key=lambda e: (_interval(e["stats"], metric)[0], e["stats"][tie]))
    if ranked:
        _, best_low, best_high = _interval(ranked[0]["stats"], metric)
        for entry in ranked:
            _, low, high = _interval(entry["stats"], metric)
            entry["overlaps"] = low <= best_high and best_low <= high
    return ranked


def _reached(value: float | None, budget: float) -> str:
    return f">{budget:,.0f}" if value is None else f"{value:,.0f}"


def _metric_cell(stats: dict, metric: str) -> str:
    if metric.endswith("_rate"):
        low, high = stats[f"{metric}_ci95_lo"], stats[f"{metric}_ci95_hi"]
        return f"{stats[metric]:.0%} [{low:.0%}, {high:.0%}]"
    unit = metric.rsplit("_", 1)[1]
    budget = stats[f"budget_{unit}"]
    med, lo, hi = (stats[f"{metric}_km_{s}"] for s in ("median", "ci95_lo", "ci95_hi"))
    return f"{_reached(med, budget)} [{_reached(lo, budget)}, {_reached(hi, budget)}]"


def _metric_title(metric: str) -> str:
    if metric.endswith("_rate"):
        return f"{metric.replace('_', ' ')} [95% CI] (more is better)"
    measure, unit = metric.rsplit("_", 1)
    return f"{measure.replace('_', ' ')}: {unit}, KM median [95% CI] (fewer is better)"


def best_markdown(
    entries_by_env: dict[str, list[dict]], metric: str, finished: int, total: int
) -> str:
    lines = [
        f"# Sweep: configurations ranked by {metric}\n",
        f"{finished} of {total} trials finished. A configuration's seed blocks are pooled; "
        "every seed counts, censored where it stopped (Kaplan-Meier). 'overlaps' marks a "
        "configuration whose 95% CI meets the best's: this many seeds do not tell them apart.\n",
    ]
    for env, entries in entries_by_env.items():
        lines += [
            f"## {env}\n",
            f"| rank | configuration | seeds | {_metric_title(metric)} | first-hit rate | "
            "solved rate | vs the best |",
            "|---:|---|---:|---:|---:|---:|---|",
        ]
        for i, entry in enumerate(entries, start=1):
            s = entry["stats"]
            versus = "best" if i == 1 else "overlaps" if entry["overlaps"] else "worse"
            lines.append(
                f"| {i} | {entry['label']} | {entry['seeds']} | {_metric_cell(s, metric)} | "
                f"{s['first_hit_rate']:.0%} | {s['solved_rate']:.0%} | {versus} |"
            )
        tied = [e["label"] for e in entries[1:] if e["overlaps"]]
        if entries:
            lines.append(
                f"\nBest: {entries[0]['label']}"
                + (
                    f"; its CI overlaps those of {', '.join(tied)}."
                    if tied
                    else "; no other CI overlaps its."
                )
                + "\n"
            )
    return "\n".join(lines)


def write_report(
    trials: Sequence[Trial], sweep_dir: Path, out: Path, rank_by: str = DEFAULT_RANK_BY
) -> dict[str, Path]:
    """Write sweep.csv, best.md and figures/ for the finished trials of a sweep into `out`
    (the sweep directory itself, or `evoac plot`'s --out); return the paths."""
    check_rank_by(rank_by)
    runs: dict[str, RunResults] = {}
    for trial in trials:
        path = trial_dir(sweep_dir, trial)
        if (path / "summary.json").is_file():
            runs[trial.name] = analysis.load_run(path)
    if not runs:
        raise EvoacError(f"sweep {str(sweep_dir)!r} has no finished trial yet")
    out = prepare_out_dir(Path(out))
    paths = {"sweep.csv": out / "sweep.csv", "best.md": out / "best.md"}
    atomic_write(paths["sweep.csv"], sweep_csv(trials, runs))
    by_env: dict[str, list[dict]] = {}
    for group in configurations(trials).values():
        done = [runs[t.name] for t in group if t.name in runs]
        if len(done) < len(group):
            continue  # a configuration is ranked on all its seeds, or not yet
        entry = {"label": configuration_label(group[0]), "runs": done, "trial": group[0]}
        entry |= {"stats": statistics(done), "seeds": sum(len(t.seeds) for t in group)}
        by_env.setdefault(group[0].env, []).append(entry)
    ranked = {env: rank(entries, rank_by) for env, entries in by_env.items()}
    atomic_write(paths["best.md"], best_markdown(ranked, rank_by, len(runs), len(trials)))
    figures = prepare_out_dir(out / "figures")
    for env, entries in ranked.items():
        for unit in UNITS:
            name = f"survival-{plots_safe(env)}-{unit}"
            series = [_series(entry, unit) for entry in entries[:FIGURE_CONFIGS]]
            label = f"training {unit}" if unit != "iterations" else unit
            paths[name] = plots.survival(series, figures / f"{name}.png", label, title=env)
    return paths


def plots_safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)


def _series(entry: dict, unit: str) -> plots.SurvivalSeries:
    curves = {}
    for measure in MEASURES:
        times = [survival.times(run, measure, unit) for run in entry["runs"]]
        events = [e for t in times for e in t.events]
        curves[measure] = analysis.km_curve(events, [c for t in times for c in t.censored_at])
    trial = entry["trial"]
    return plots.SurvivalSeries(
        label=entry["label"],
        algo=trial.algo,
        variant="",
        preset=trial.preset,
        first_hit=curves["first_hit"],
        solved=curves["solved"],
        seeds=entry["seeds"],
    )
