"""Figures drawn from results files only: learning curves, comparisons, distributions."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from evoac.analysis import RunResults, mean_ci_band  # noqa: E402

PAPER_FIGURES = {
    "a2c": "Fig. 11",
    "es": "Figs. 6, 12",
    "es-best": "Fig. 7",
    "vanilla-ea2c": "Fig. 13",
    "ea2c": "Figs. 9, 14",
}


def smooth(matrix: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average along the last axis, NaN-aware (NaN stays NaN)."""
    if window <= 1:
        return matrix
    valid = ~np.isnan(matrix)
    filled = np.where(valid, matrix, 0.0)
    kernel = np.ones(window)
    sums = np.apply_along_axis(lambda r: np.convolve(r, kernel)[: r.size], -1, filled)
    counts = np.apply_along_axis(
        lambda r: np.convolve(r, kernel)[: r.size], -1, valid.astype(float)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(valid, sums / counts, np.nan)


def _window(num_iterations: int) -> int:
    return max(1, num_iterations // 50)


def _x_axis(run: RunResults, x: str) -> tuple[np.ndarray, str]:
    if x == "episodes":
        return run.episodes_axis, "cumulative training episodes"
    return run.iterations, "iteration (generation / epoch)"


def _threshold(ax, run: RunResults) -> None:
    ax.axhline(
        run.summary["threshold"], color="black", linestyle="--", linewidth=1, label="threshold"
    )


def learning_curve(
    run: RunResults, path: Path, x: str = "episodes", max_seed_lines: int = 100
) -> Path:
    """Return of the training episodes against `x`: seed mean, 95% CI band, faint seed lines."""
    returns = run.curves["return_mean"]
    window = _window(returns.shape[1])
    smoothed = smooth(returns, window)
    xs, xlabel = _x_axis(run, x)
    mean, lo, hi = mean_ci_band(smoothed)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    rows = smoothed[:max_seed_lines]
    # One collection, not a line per seed: far faster to draw, and `loc="best"` below then
    # places the legend against the mean and the band only.
    segments = np.stack([np.broadcast_to(xs, rows.shape), rows], axis=-1)
    ax.add_collection(LineCollection(segments, colors="tab:blue", alpha=0.08, linewidths=0.7))
    ax.fill_between(xs, lo, hi, color="tab:blue", alpha=0.3, label="95% CI of the mean")
    ax.plot(xs, mean, color="tab:blue", linewidth=2, label=f"mean over {returns.shape[0]} seeds")
    evals = run.curves.get("eval_return_mean")
    if evals is not None:
        evaluated = ~np.all(np.isnan(evals), axis=0)
        if evaluated.any():
            eval_mean, _, _ = mean_ci_band(evals[:, evaluated])
            ax.plot(
                xs[evaluated],
                eval_mean,
                color="tab:orange",
                linewidth=1.5,
                linestyle="-",
                marker=".",
                markersize=3,
                label="evaluation of the current policy (mean)",
            )
    _threshold(ax, run)
    paper = PAPER_FIGURES.get(run.algo, "")
    ax.set_title(
        f"{run.algo} on {run.summary['env']} ({run.summary.get('preset', '')} preset)"
        + (f", cf. paper {paper}" if paper else "")
    )
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"training episode return (moving avg, {window} it.)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def comparison(runs: Sequence[RunResults], path: Path, x: str = "episodes") -> Path:
    """Seed-mean learning curves of several runs on one set of axes, with 95% CI bands."""
    fig, ax = plt.subplots(figsize=(7.2, 4.4), dpi=110)
    for i, run in enumerate(runs):
        returns = run.curves["return_mean"]
        smoothed = smooth(returns, _window(returns.shape[1]))
        xs, xlabel = _x_axis(run, x)
        mean, lo, hi = mean_ci_band(smoothed)
        color = f"C{i}"
        ax.fill_between(xs, lo, hi, color=color, alpha=0.2)
        ax.plot(
            xs,
            mean,
            color=color,
            linewidth=2,
            label=f"{run.algo} ({run.summary.get('preset', '')})",
        )
    if runs:
        _threshold(ax, runs[0])
        ax.set_title(f"All methods on {runs[0].summary['env']}: seed mean and 95% CI")
        ax.set_xlabel(xlabel)
    ax.set_ylabel("training episode return (moving avg)")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def first_hit_distribution(runs: Sequence[RunResults], path: Path) -> Path:
    """Box plot of first-hit episodes per run, with the seeds as points and the hit rate."""
    fig, ax = plt.subplots(figsize=(7.2, 4.2), dpi=110)
    labels, data = [], []
    for run in runs:
        values = [
            p["first_hit_episodes"]
            for p in run.summary["per_seed"]
            if p["first_hit_episodes"] is not None
        ]
        rate = run.summary["aggregate"]["first_hit_rate"]
        labels.append(f"{run.algo}\n({rate:.0%} hit)")
        data.append(values if values else [np.nan])
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels)
    rng = np.random.default_rng(0)
    for i, values in enumerate(data, start=1):
        ax.scatter(
            i + rng.uniform(-0.15, 0.15, len(values)), values, s=6, alpha=0.5, color=f"C{i - 1}"
        )
    if runs:
        first = runs[0].summary
        ax.set_title(
            f"Training episodes to first hit (return {first['threshold']:g}) on {first['env']}"
        )
    ax.set_ylabel("cumulative training episodes")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
