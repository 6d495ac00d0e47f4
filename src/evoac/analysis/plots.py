"""Figures drawn from results files only: learning curves, comparisons, distributions, survival.

A run looks the same in every figure, whatever its place among the arguments: colour from its
algorithm (`ALGO_COLOURS`, else a stable hash of the name), line style from its variant (greedy
solid, sampled dashed, unknown solid), marker from its preset (paper none, tuned circles,
mountaincar squares, others hashed; `_distinct` breaks a hash tie), so presets stay apart.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from evoac import analysis  # noqa: E402
from evoac.analysis import RunResults, mean_ci_band  # noqa: E402

PAPER_FIGURES = {
    "a2c": "Fig. 11",
    "es": "Figs. 6, 12",
    "es-best": "Fig. 7",
    "vanilla-ea2c": "Fig. 13",
    "ea2c": "Figs. 9, 14",
}
ALGO_COLOURS = {
    "a2c": "tab:blue",
    "es": "tab:orange",
    "es-best": "tab:red",
    "vanilla-ea2c": "tab:purple",
    "ea2c": "tab:green",
}
FALLBACK_COLOURS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
VARIANT_LINESTYLES = {"greedy": "-", "sampled": "--"}
PRESET_MARKERS = {"": "", "paper": "", "tuned": "o", "mountaincar": "s"}
FALLBACK_MARKERS = ("^", "v", "D", "P", "X", "*", "<", ">")
MAX_POINTS = 400  # x points drawn per curve: enough for a 6-inch figure, fast at 10^4 iterations
X_LABELS = {
    "episodes": "cumulative training episodes",
    "iterations": "iteration (generation / epoch)",
    "steps": "cumulative training environment steps",
}


def _stable_pick(name: str, options: Sequence[str]) -> str:
    # crc32, not hash(): str hashes are salted per process and the colours must not change.
    return options[zlib.crc32(name.encode()) % len(options)]


def style(algo: str, variant: str = "", preset: str = "") -> dict:
    """Matplotlib line keywords for a run of `algo`, `variant`, `preset` (see the module doc)."""
    marker = PRESET_MARKERS.get(preset)
    return {
        "color": ALGO_COLOURS.get(algo) or _stable_pick(algo, FALLBACK_COLOURS),
        "linestyle": VARIANT_LINESTYLES.get(variant, "-"),
        "marker": _stable_pick(preset, FALLBACK_MARKERS) if marker is None else marker,
    }


def _distinct(styles: list[dict]) -> list[dict]:
    """The styles, with a later one that looks exactly like an earlier one given a free marker."""
    seen, out = set(), []
    for item in styles:
        item = dict(item)
        for marker in FALLBACK_MARKERS:
            if (item["color"], item["linestyle"], item["marker"]) not in seen:
                break
            item["marker"] = marker
        seen.add((item["color"], item["linestyle"], item["marker"]))
        out.append(item)
    return out


def run_style(run: RunResults) -> dict:
    """`style` of a run: its algorithm, variant (summary `variant`, "" if absent) and preset."""
    return style(run.algo, run.summary.get("variant") or "", run.summary.get("preset") or "")


def run_label(run: RunResults) -> str:
    """'es (paper, greedy)': algorithm (preset, variant), leaving out parts that are unknown."""
    detail = ", ".join(p for p in (run.summary.get("preset"), run.summary.get("variant")) if p)
    return f"{run.algo} ({detail})" if detail else run.algo


def _marks(xs: np.ndarray) -> int:
    return max(1, xs.size // 8)  # a few markers along a line, not one per point


def smooth(matrix: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average along the last axis, NaN-aware (NaN stays NaN)."""
    if window <= 1:
        return matrix
    valid = ~np.isnan(matrix)
    filled = np.where(valid, matrix, 0.0)
    kernel = np.ones(window)
    trailing = lambda r: np.convolve(r, kernel)[: r.size]  # noqa: E731
    sums = np.apply_along_axis(trailing, -1, filled)
    counts = np.apply_along_axis(trailing, -1, valid.astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(valid, sums / counts, np.nan)


def seed_band(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per column of [seeds, x]: seed mean, 95% band of it, and how many seeds have a value.

    The band is the t-interval of the mean clipped to the lowest and highest seed at that x.
    At 2-4 seeds the t quantile (12.7 at two) throws the bare interval far outside any return
    the environment can give, while the seeds' own range always lies inside it; a percentile
    bootstrap would give about that range at so few seeds anyway. Clipping keeps the t-interval
    where it says something (many seeds) with no resampling noise and no cost.
    """
    mean, lo, hi = mean_ci_band(matrix)
    counts = np.sum(~np.isnan(matrix), axis=0)
    seeded = counts > 0  # an x with no seed left stays NaN, without numpy's warning
    lowest = np.min(np.where(np.isnan(matrix), np.inf, matrix), axis=0, initial=np.inf)
    highest = np.max(np.where(np.isnan(matrix), -np.inf, matrix), axis=0, initial=-np.inf)
    lo = np.where(seeded, np.maximum(lo, lowest), np.nan)
    hi = np.where(seeded, np.minimum(hi, highest), np.nan)
    return mean, lo, hi, counts


def seeds_text(counts: np.ndarray) -> str:
    """'4 seeds', or '4 → 1 seeds' where seeds stopped (early stopping) before the last x."""
    counts = np.asarray(counts)[np.asarray(counts) > 0]
    if counts.size == 0:
        return "0 seeds"
    most, last = int(counts.max()), int(counts[-1])
    return f"{most} seeds" if most == last else f"{most} → {last} seeds"


def _on_x(run: RunResults, matrix: np.ndarray, x: str) -> tuple[np.ndarray, np.ndarray]:
    """`matrix` [seeds, iterations] against `x`, at most `MAX_POINTS` columns.

    Iterations, and episodes where every iteration spends the same number, are one axis
    shared by all seeds; steps (and varying episodes) are each seed's own cumulative
    `train_steps` (`train_episodes`), so every seed is interpolated onto a common grid, NaN
    outside what that seed covered (before its first iteration, after it stopped).
    """
    shared = run.iterations if x == "iterations" else run.episodes_axis
    if x in ("episodes", "iterations") and shared is not None:
        xs = shared
        kept = ~np.all(np.isnan(matrix), axis=0)  # e.g. evaluation only every k iterations
        xs, matrix = xs[kept], matrix[:, kept]
        idx = np.unique(np.linspace(0, xs.size - 1, min(xs.size, MAX_POINTS)).round().astype(int))
        return xs[idx], matrix[:, idx]
    if x not in ("episodes", "steps"):
        raise ValueError(f"x must be one of {', '.join(X_LABELS)}, not {x!r}")
    cumulative = run.curves[f"train_{x}"]
    grid = np.linspace(np.nanmin(cumulative), np.nanmax(cumulative), MAX_POINTS)
    out = np.full((matrix.shape[0], grid.size), np.nan)
    for i, (seed_xs, values) in enumerate(zip(cumulative, matrix, strict=True)):
        ok = ~np.isnan(seed_xs) & ~np.isnan(values)
        if ok.any():
            out[i] = np.interp(grid, seed_xs[ok], values[ok], left=np.nan, right=np.nan)
    return grid, out


NO_RETURN_BELOW = -1e30
"""Training returns below this are a learner's "no episode finished yet" (PPO's `NO_RETURN`,
the lowest float32): not drawn."""


def _smoothed_returns(run: RunResults, x: str) -> tuple[np.ndarray, np.ndarray, int]:
    returns = run.curves["return_mean"]
    returns = np.where(returns < NO_RETURN_BELOW, np.nan, returns)
    window = max(1, returns.shape[1] // 50)  # about 50 windows across the run
    xs, values = _on_x(run, smooth(returns, window), x)
    return xs, values, window


MIN_SEED_SHARE = 0.25
"""Means are drawn only where at least this share of a run's seeds still train: after early
stopping, the few seeds left are the slow ones, and their mean says little of the run."""


def _while_enough_seeds(n: np.ndarray, *arrays: np.ndarray) -> list[np.ndarray]:
    """`arrays` with NaN where fewer than `MIN_SEED_SHARE` of the seeds are behind the mean."""
    few = n < max(1, MIN_SEED_SHARE * n.max(initial=0))  # no finished episode yet: n empty
    return [np.where(few, np.nan, a) for a in arrays]


def _seed_axis(ax, curves: list[tuple[np.ndarray, np.ndarray, dict]]) -> None:
    """Dotted step lines of the seeds behind each mean, on a right axis, where that changes."""
    changing = [(xs, n, st) for xs, n, st in curves if np.unique(n[n > 0]).size > 1]
    if not changing:
        return
    twin = ax.twinx()
    top = max(int(n.max()) for _, n, _ in changing)
    for xs, n, st in changing:
        twin.step(xs, n, where="post", color=st["color"], linestyle=":", linewidth=1, alpha=0.8)
    twin.set_ylim(0, 4 * top)  # the counts in the lowest quarter, below most of the returns
    twin.set_yticks(np.unique(np.linspace(0, top, 5).round()))
    twin.set_ylabel("seeds behind the mean (dotted)")
    ax.set_zorder(twin.get_zorder() + 1)  # the legend above the counts
    ax.patch.set_visible(False)


def _threshold(ax, run: RunResults) -> None:
    ax.axhline(run.summary["threshold"], color="black", ls="--", lw=1, label="threshold")


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def learning_curve(
    run: RunResults, path: Path, x: str = "episodes", max_seed_lines: int = 100
) -> Path:
    """Training return against `x` (episodes, iterations, steps): seed mean, band, seed lines.

    The band is `seed_band`'s; the legend and a dotted right-hand count show how many seeds
    are behind the mean where early stopping thins them.
    """
    xs, smoothed, window = _smoothed_returns(run, x)
    mean, lo, hi, n = seed_band(smoothed)
    mean, lo, hi = _while_enough_seeds(n, mean, lo, hi)
    st = run_style(run)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    rows = smoothed[:max_seed_lines]
    # One collection, not a line per seed: far faster to draw, and `loc="best"` below then
    # places the legend against the mean and the band only.
    segments = np.stack([np.broadcast_to(xs, rows.shape), rows], axis=-1)
    ax.add_collection(LineCollection(segments, colors=st["color"], alpha=0.08, linewidths=0.7))
    ax.fill_between(xs, lo, hi, color=st["color"], alpha=0.3, label="95% CI of the mean")
    ax.plot(xs, mean, lw=2, markevery=_marks(xs), label=f"mean over {seeds_text(n)}", **st)
    evals = run.curves.get("eval_return_mean")
    if evals is not None and not np.all(np.isnan(evals)):
        eval_xs, eval_values = _on_x(run, evals, x)
        label = "evaluation of the current policy (mean)"
        ax.plot(eval_xs, seed_band(eval_values)[0], c="dimgray", marker=".", ms=3, label=label)
    _threshold(ax, run)
    paper = PAPER_FIGURES.get(run.algo, "")
    ax.set_title(
        f"{run_label(run)} on {run.summary['env']}" + (f", cf. paper {paper}" if paper else "")
    )
    ax.set_xlabel(X_LABELS[x])
    ax.set_ylabel(f"training return, moving average over {window} iterations")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    _seed_axis(ax, [(xs, n, st)])
    return _save(fig, path)


def comparison(
    runs: Sequence[RunResults], path: Path, x: str = "episodes", log_x: bool = False
) -> Path:
    """Seed-mean learning curves of several runs against `x`, with `seed_band` bands, each
    drawn while at least `MIN_SEED_SHARE` of its seeds train."""
    fig, ax = plt.subplots(figsize=(7.2, 4.4 + 0.17 * len(runs)), dpi=110)
    drawn = [_smoothed_returns(run, x) for run in runs]
    windows = {window for _, _, window in drawn}
    counts = []
    styles = _distinct([run_style(r) for r in runs])
    for run, (xs, smoothed, window), st in zip(runs, drawn, styles, strict=True):
        mean, lo, hi, n = seed_band(smoothed)
        mean, lo, hi = _while_enough_seeds(n, mean, lo, hi)
        ax.fill_between(xs, lo, hi, color=st["color"], alpha=0.2)
        extra = f", over {window} it." if len(windows) > 1 else ""
        text = f"{run_label(run)}: {seeds_text(n)}{extra}"
        ax.plot(xs, mean, linewidth=2, markevery=_marks(xs), label=text, **st)
        counts.append((xs, n, st))
    if runs:
        _threshold(ax, runs[0])
        share = f"{MIN_SEED_SHARE:.0%}"
        ax.set_title(
            f"All methods on {runs[0].summary['env']}: seed mean and 95% CI\n"
            f"(drawn while at least {share} of a run's seeds train)",
            fontsize=10,
        )
    ax.set_xlabel(X_LABELS[x])
    if log_x:
        ax.set_xscale("log")
    over = f"{windows.pop()} it." if len(windows) == 1 else "window in legend"
    ax.set_ylabel(f"training return (moving average, {over})")
    if runs:  # under the axes: the curves fill the plot
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), frameon=False)
    ax.grid(alpha=0.3)
    _seed_axis(ax, counts)
    return _save(fig, path)


def first_hit_distribution(runs: Sequence[RunResults], path: Path) -> Path:
    """Box plot of first-hit episodes per run, with the seeds as points and the hit rate."""
    fig, ax = plt.subplots(figsize=(7.2, 4.2), dpi=110)
    labels, data = [], []
    for run in runs:
        values = [p["first_hit_episodes"] for p in run.summary["per_seed"]]
        values = [v for v in values if v is not None]
        rate = run.summary["aggregate"]["first_hit_rate"]
        tick = run_label(run).replace(" (", "\n(")  # narrow ticks: the details a line lower
        labels.append(f"{tick}\n{rate:.0%} hit")
        data.append(values if values else [np.nan])
    # Black medians: matplotlib's default orange would read as es.
    boxes = ax.boxplot(data, showfliers=False, medianprops={"color": "black"})["boxes"]
    ax.set_xticks(range(1, len(labels) + 1), labels)
    rng = np.random.default_rng(0)
    styles = _distinct([run_style(r) for r in runs])
    for box, st in zip(boxes, styles, strict=False):  # boxplot([]) draws one empty box
        box.set_color(st["color"])
    for i, (values, st) in enumerate(zip(data, styles, strict=True), start=1):
        jitter = i + rng.uniform(-0.15, 0.15, len(values))
        ax.scatter(jitter, values, s=12, alpha=0.7, color=st["color"], marker=st["marker"] or "o")
    if runs:
        first = runs[0].summary
        ax.set_title(
            f"Training episodes to first hit (return {first['threshold']:g}) on {first['env']}"
        )
    ax.set_ylabel("cumulative training episodes")
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


@dataclass(frozen=True)
class SurvivalSeries:
    """One run's Kaplan-Meier curves of time to first hit and to solved (None: not measured)."""

    label: str
    algo: str
    variant: str
    preset: str
    first_hit: analysis.KMCurve | None
    solved: analysis.KMCurve | None
    seeds: int


def survival(
    series: Sequence[SurvivalSeries],
    path: Path,
    unit: str,
    log_x: bool = True,
    title: str | None = None,
) -> Path:
    """Fraction of seeds that have reached the criterion against `unit`: first hit | solved.

    Each curve is 1 - Kaplan-Meier survival as a right-continuous step, with its pointwise 95%
    band; seeds that never reached it count as censored, so a curve ends below 1. `title`
    (e.g. the environment) is added to the figure's title.
    """
    tall = 4.2 + 0.17 * len(series)  # the legends go under the panels
    fig, axes = plt.subplots(1, 2, figsize=(10.0, tall), dpi=110, sharey=True)
    styles = _distinct([style(s.algo, s.variant, s.preset) for s in series])
    for ax, field, name in zip(axes, ("first_hit", "solved"), ("first hit", "solved"), strict=True):
        for item, st in zip(series, styles, strict=True):
            curve = getattr(item, field)
            if curve is None:
                continue
            t = np.asarray(curve.t, dtype=float).copy()
            values = [1 - np.asarray(a, dtype=float) for a in (curve.survival, curve.hi, curve.lo)]
            if log_x:  # t = 0 has no place on a log axis; moved onto the first t > 0 it keeps
                t[0] = t[min(1, t.size - 1)]  # the curve's rise from its starting value there
                kept = t > 0
                t, values = t[kept], [v[kept] for v in values]
            reached, lo, hi = values
            ax.fill_between(t, lo, hi, step="post", color=st["color"], alpha=0.15)
            text = f"{item.label}: {curve.events}/{item.seeds} seeds"
            ax.step(t, reached, where="post", linewidth=1.6, markevery=_marks(t), label=text, **st)
        ax.set_title(name)
        ax.set_xlabel(unit)
        if log_x:
            ax.set_xscale("log")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    axes[0].set_ylabel("fraction of seeds that reached it")
    suptitle = "Seeds that reached the criterion (Kaplan-Meier, 95% band)"
    fig.suptitle(suptitle + (f": {title}" if title else ""))
    return _save(fig, path)
