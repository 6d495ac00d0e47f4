"""The paper's experiment in one call: train the five systems, then tables, tests and figures.

`reproduce` trains; `report` reads results directories only, so figures and tables can be
redrawn (`evoac plot`) without retraining.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from itertools import combinations
from pathlib import Path
from typing import Any

from evoac import analysis, plots
from evoac.analysis import RunResults, load_run
from evoac.envs import EvoacError, get_env_spec
from evoac.registry import get_entry

PAPER_ALGORITHMS = ("a2c", "es", "es-best", "vanilla-ea2c", "ea2c")
PAPER_FIRST_HIT = {"es": 1160, "a2c": 266, "vanilla-ea2c": 226}
"""Episodes to reach reward 200 on CartPole, mean of 100 runs (paper section 3.1.1)."""

TABLE_COLUMNS = (
    "algo",
    "preset",
    "env",
    "seeds",
    "first_hit_mean",
    "first_hit_median",
    "first_hit_iqm",
    "first_hit_ci95_lo",
    "first_hit_ci95_hi",
    "first_hit_rate",
    "solved_mean",
    "solved_ci95_lo",
    "solved_ci95_hi",
    "solved_rate",
    "iterations_to_first_hit_mean",
    "train_steps_total",
    "wall_time_s",
    "paper_first_hit",
)

DEFINITIONS = (
    "First hit: cumulative training episodes at the end of the iteration in which a training "
    "episode first returned at least the threshold (the paper's measure). Solved: cumulative "
    "training episodes when the current policy's evaluation on 100 episodes first averaged at "
    "least the solve score (on MountainCar-v0 confirmed by 500 fresh episodes). Training "
    "episodes are every episode an algorithm ran to decide an update, ES population "
    "evaluations and E-A2C member training included; evaluation "
    "episodes are not charged. Means, medians, IQMs and 95% percentile-bootstrap CIs are over "
    "the seeds that reached the criterion; the rate says how many did. Paper figures are "
    "means over 100 runs on CartPole (a dash: the paper gives none)."
)


def table_row(run: RunResults) -> dict[str, Any]:
    agg = run.summary["aggregate"]
    hit, solved = agg["first_hit_episodes"], agg["solved_episodes"]
    env = run.summary["env"]
    paper = PAPER_FIRST_HIT.get(run.algo) if env.startswith("CartPole") else None
    return {
        "algo": run.algo,
        "preset": run.summary.get("preset", ""),
        "env": env,
        "seeds": len(run.summary["seeds"]),
        "first_hit_mean": hit["mean"],
        "first_hit_median": hit["median"],
        "first_hit_iqm": hit["iqm"],
        "first_hit_ci95_lo": hit["ci95"][0],
        "first_hit_ci95_hi": hit["ci95"][1],
        "first_hit_rate": agg["first_hit_rate"],
        "solved_mean": solved["mean"],
        "solved_ci95_lo": solved["ci95"][0],
        "solved_ci95_hi": solved["ci95"][1],
        "solved_rate": agg["solved_rate"],
        "iterations_to_first_hit_mean": agg["first_hit_iteration"]["mean"],
        "train_steps_total": run.summary["train_steps_total"],
        "wall_time_s": run.summary["wall_time_s"],
        "paper_first_hit": paper,
    }


def _num(value: Any, digits: int = 0) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _ci(lo: Any, hi: Any) -> str:
    return "–" if lo is None else f"[{lo:.0f}, {hi:.0f}]"


def table_markdown(rows: Sequence[dict]) -> str:
    header = (
        "| algo | preset | seeds | first hit: mean | median | IQM | 95% CI | hit rate | "
        "solved: mean | 95% CI | solved rate | iterations to hit | env steps | wall s | paper |\n"
        "|---|---|---:|---:|---:|---:|---|---:|---:|---|---:|---:|---:|---:|---:|\n"
    )
    lines = [
        f"| {r['algo']} | {r['preset']} | {r['seeds']} | {_num(r['first_hit_mean'])} | "
        f"{_num(r['first_hit_median'])} | {_num(r['first_hit_iqm'])} | "
        f"{_ci(r['first_hit_ci95_lo'], r['first_hit_ci95_hi'])} | {r['first_hit_rate']:.0%} | "
        f"{_num(r['solved_mean'])} | {_ci(r['solved_ci95_lo'], r['solved_ci95_hi'])} | "
        f"{r['solved_rate']:.0%} | {_num(r['iterations_to_first_hit_mean'], 1)} | "
        f"{r['train_steps_total']:,} | {_num(r['wall_time_s'], 1)} | {_num(r['paper_first_hit'])} |"
        for r in rows
    ]
    return header + "\n".join(lines) + "\n"


def comparisons(runs: Sequence[RunResults]) -> list[dict[str, Any]]:
    """Every pair of runs, on first-hit and solved episodes (fewer is better; never = worst)."""
    results = []
    for a, b in combinations(runs, 2):
        for measure, key in (("first_hit", "first_hit_episodes"), ("solved", "solved_episodes")):
            x = [p[key] for p in a.summary["per_seed"]]
            y = [p[key] for p in b.summary["per_seed"]]
            stat = analysis.probability_of_improvement(x, y)
            results.append(
                {
                    "measure": measure,
                    "a": a.algo,
                    "b": b.algo,
                    "p_a_fewer_episodes": stat["p_improvement"],
                    "ci95_lo": stat["ci95"][0],
                    "ci95_hi": stat["ci95"][1],
                    "mannwhitney_p": stat["p_value"],
                }
            )
    return results


def comparisons_markdown(rows: Sequence[dict]) -> str:
    out = [
        "P(A < B): probability that a seed of A needs fewer training episodes than a seed of B "
        "(ties count half; a seed that never got there counts as worst), with its 95% bootstrap "
        "CI and the two-sided Mann-Whitney U p-value. Above 0.5 with a CI clear of 0.5: A is "
        "faster.\n",
        "| measure | A | B | P(A < B) | 95% CI | p-value |",
        "|---|---|---|---:|---|---:|",
    ]
    for r in rows:
        ci = "–" if r["ci95_lo"] is None else f"[{r['ci95_lo']:.2f}, {r['ci95_hi']:.2f}]"
        p = "–" if r["p_a_fewer_episodes"] is None else f"{r['p_a_fewer_episodes']:.2f}"
        pv = "–" if r["mannwhitney_p"] is None else f"{r['mannwhitney_p']:.2g}"
        out.append(f"| {r['measure']} | {r['a']} | {r['b']} | {p} | {ci} | {pv} |")
    return "\n".join(out) + "\n"


def _csv(rows: Sequence[dict], columns: Sequence[str]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row[k] is None else row[k] for k in columns})
    return buffer.getvalue()


def report(run_dirs: Sequence[str | Path], out: str | Path) -> dict[str, Path]:
    """Write tables, comparisons and figures for finished runs into `out`; return the paths."""
    from evoac.runner import _atomic_write, prepare_out_dir

    runs = [load_run(d) for d in run_dirs]
    if not runs:
        raise EvoacError("no run directories given")
    out = prepare_out_dir(Path(out))
    fig_dir = prepare_out_dir(out / "figures")
    rows = [table_row(r) for r in runs]
    presets = sorted({r["preset"] for r in rows})
    env = rows[0]["env"]
    title = f"# evoac reproduce: {env}, preset(s) {', '.join(presets)}\n\n"
    paths = {
        "table.md": out / "table.md",
        "table.csv": out / "table.csv",
        "comparisons.md": out / "comparisons.md",
        "comparisons.csv": out / "comparisons.csv",
    }
    _atomic_write(paths["table.md"], title + table_markdown(rows) + "\n" + DEFINITIONS + "\n")
    _atomic_write(paths["table.csv"], _csv(rows, TABLE_COLUMNS))
    pairs = comparisons(runs)
    _atomic_write(paths["comparisons.md"], comparisons_markdown(pairs))
    _atomic_write(
        paths["comparisons.csv"],
        _csv(
            pairs,
            ("measure", "a", "b", "p_a_fewer_episodes", "ci95_lo", "ci95_hi", "mannwhitney_p"),
        ),
    )
    for run in runs:
        tag = f"{run.algo}-{run.summary.get('preset', '')}"
        paths[f"{tag}-episodes"] = plots.learning_curve(
            run, fig_dir / f"{tag}-episodes.png", "episodes"
        )
        paths[f"{tag}-iterations"] = plots.learning_curve(
            run, fig_dir / f"{tag}-iterations.png", "iterations"
        )
    paths["comparison"] = plots.comparison(runs, fig_dir / "comparison.png")
    paths["first_hit"] = plots.first_hit_distribution(runs, fig_dir / "first-hit-distribution.png")
    return paths


DEFAULT_PRESETS = {"MountainCar-v0": "paper,mountaincar"}
"""What `reproduce` runs without `preset`, per environment (else `paper`): on MountainCar the
paper's settings, which fail as the paper says, beside the exploration presets."""


def reproduce(
    env_id: str = "CartPole-v0",
    num_seeds: int = 100,
    out: str | Path = "runs/reproduce",
    preset: str | None = None,
    algorithms: Sequence[str] = PAPER_ALGORITHMS,
    max_episodes: int | None = None,
    early_stop: bool = False,
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Train every algorithm with `preset` on `env_id`, then `report` into `out`.

    `preset` may list several, comma-separated (default: `DEFAULT_PRESETS` of the env, else
    `paper`); each algorithm runs each listed preset it has. Each run lands in
    `out/runs/ALGO-PRESET`. An algorithm with none of the listed presets runs its `paper`
    preset (so `--preset mountaincar` puts the exploration presets beside the paper's
    baselines; the table's preset column says which ran); a preset no algorithm has is an
    error. `early_stop` is off by default so that every seed's learning curve covers the
    whole budget (first hit and solved do not depend on it).
    A run already in `out` with the same settings is reused (finished) or resumed (killed);
    `overwrite` retrains it. While one algorithm trains, the next one's program compiles in a
    background thread (`evoac.runner.compile_ahead`; its summary's `compiled_ahead_s`).
    """
    from evoac.registry import build_config
    from evoac.runner import RunConfig, compile_ahead, make_progress, prepare_out_dir, train

    get_env_spec(env_id)
    preset = preset or DEFAULT_PRESETS.get(env_id, "paper")
    wanted = [name.strip() for name in preset.split(",") if name.strip()]
    entries = [get_entry(a) for a in algorithms]
    known = sorted({name for entry in entries for name in entry.presets})
    for name in wanted or [preset]:
        if not any(name in entry.presets for entry in entries):
            raise EvoacError(
                f"preset {name!r} is not defined for any of {', '.join(algorithms)}; "
                f"presets: {', '.join(known)}"
            )
    jobs = []  # (entry, preset name)
    for entry in entries:
        own = [name for name in wanted if name in entry.presets] or ["paper"]
        jobs += [(entry, name) for name in own]
    out = prepare_out_dir(Path(out))
    runs_dir = prepare_out_dir(out / "runs")
    run_dirs = []
    bar = make_progress() if progress else None
    if bar is not None:
        bar.start()
        overall = bar.add_task(f"reproduce {env_id}", total=len(jobs), stats=f"preset {preset}")

    def job_run(entry: Any, name: str) -> tuple[RunConfig, Any, Path]:
        run = RunConfig(
            algo=entry.name,
            env_id=env_id,
            preset=name,
            num_seeds=num_seeds,
            max_episodes=max_episodes or entry.default_max_episodes,
            early_stop=early_stop,
        )
        return run, build_config(entry.name, name), runs_dir / f"{entry.name}-{name}"

    try:
        ahead = None
        for i, (entry, name) in enumerate(jobs):
            run, config, run_dir = job_run(entry, name)
            if ahead is not None:
                ahead.join()  # compiled now, and not twice
                ahead = None
            if i + 1 < len(jobs):
                # The next algorithm compiles (one core) while this one trains; a run that is
                # already there may be finished and need no program.
                next_run, next_config, next_dir = job_run(*jobs[i + 1])
                if overwrite or not next_dir.exists():
                    ahead = compile_ahead(next_run, next_config)
            train(
                run,
                config,
                out=run_dir,
                progress=bar or False,
                overwrite=overwrite,
                resume=not overwrite,
            )
            run_dirs.append(run_dir)
            if bar is not None:
                bar.advance(overall)
    finally:
        if bar is not None:
            bar.stop()
    paths = report(run_dirs, out)
    _write_manifest(out, env_id, preset, num_seeds, run_dirs)
    return paths


def _write_manifest(
    out: Path, env_id: str, preset: str, num_seeds: int, run_dirs: list[Path]
) -> None:
    from evoac.runner import _atomic_write

    manifest = {
        "env": env_id,
        "preset": preset,
        "seeds": num_seeds,
        "runs": [str(p.relative_to(out)) for p in run_dirs],
    }
    _atomic_write(out / "reproduce.json", json.dumps(manifest, indent=2))
