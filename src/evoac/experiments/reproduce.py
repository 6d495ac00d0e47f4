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

from evoac import analysis
from evoac.algorithms import registry
from evoac.algorithms.registry import VARIANTS, get_entry
from evoac.analysis import RunResults, load_run, plots, survival
from evoac.analysis.survival import MEASURES, SOLVED_MARKS, UNITS
from evoac.envs import get_env_spec
from evoac.errors import EvoacError
from evoac.experiments import verdict
from evoac.runner import (
    atomic_write,
    config_digest,
    config_record,
    existing_run_files,
    inspect_run,
    prepare_out_dir,
)

PAPER_ALGORITHMS = ("a2c", "es", "es-best", "vanilla-ea2c", "ea2c")
PAPER_FIRST_HIT = {"es": 1160, "a2c": 266, "vanilla-ea2c": 226}
"""Episodes to reach reward 200 on CartPole, mean of 100 runs (paper section 3.1.1)."""
PAPER_CONVERGED = {"a2c": 75, "es": 150, "vanilla-ea2c": 125}
"""Epochs (iterations) until the average reward 'reaches 200 consistently' (paper section 4;
of E-A2C it says only that it is the quickest)."""

TABLE_COLUMNS = (
    "algo",
    "preset",
    "variant",
    "env",
    "unit",
    "seeds",
    "budget",
    *(
        f"{measure}_{stat}"
        for measure in MEASURES
        for stat in ("km_median", "km_ci95_lo", "km_ci95_hi", "rmst", "rate")
    ),
    "first_hit_sources",
    # Secondary: over the seeds that got there only.
    "first_hit_mean",
    "first_hit_median",
    "first_hit_iqm",
    "first_hit_ci95_lo",
    "first_hit_ci95_hi",
    "solved_mean",
    "solved_ci95_lo",
    "solved_ci95_hi",
    "iterations_to_first_hit_mean",
    "train_steps_total",
    "wall_time_s",
    "paper_first_hit",
    "paper_converged_iteration",
)

STEP_EVAL_MARKS = 500
"""Evaluations of a run with a step budget (a preset counted in steps, as `rlzoo`): after
the whole iterations that can spend at most budget/500 steps (1,000 steps on CartPole-v0),
not after every iteration of a few dozen steps, whose evaluations would cost 100 times its
training."""

DEFINITIONS = (
    "First hit: the end of the iteration in which a training episode first returned at least "
    "the threshold (the paper's measure). Solved: the current policy's evaluation on 100 "
    "greedy episodes first averaged at least the solve score (on MountainCar-v0 confirmed by "
    "500 fresh episodes). Training episodes are every episode an algorithm ran to decide an "
    "update, ES population evaluations and E-A2C member training included; evaluation "
    "episodes are not charged. An iteration is one A2C update, one ES generation, one Vanilla "
    "E-A2C round (ES generation + A2C update) or one E-A2C generation (n-step A2C, the rlzoo "
    "preset: one update on num_envs x num_steps steps). A preset counted in episodes is "
    "evaluated after every iteration and shares the episode budget; one counted in env steps "
    "(rlzoo) runs its own step budget (rl-zoo's n_timesteps) and is evaluated at "
    f"{STEP_EVAL_MARKS} marks of it, so its solved is read at those marks. In episodes, "
    "solved is read at the same marks for all, "
    f"every {SOLVED_MARKS} training episodes (the first mark by which an evaluation passed), "
    "in iterations and steps at the iteration itself. Every seed counts: a seed that did not "
    "get there is right-censored where it stopped training (the budget unless it diverged); "
    "KM is the Kaplan-Meier median with its 95% CI ('>B': not reached within the budget B), "
    "RMST the restricted mean up to the budget. Variant: how ES candidates and E-A2C's "
    "selection episodes act (greedy: argmax; sampled: drawn from the policy, as A2C's "
    "episodes always are). Paper: episodes to first hit, mean of 100 runs (section 3.1.1), "
    "and epochs to convergence read off its figures (section 4); a dash: it gives none."
)


def _km_row(run: RunResults, unit: str) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for measure in MEASURES:
        t = survival.times(run, measure, unit)
        km = analysis.km_summary(t.events, t.censored_at, tau=t.budget)
        finishers = analysis.describe(t.events)
        row |= {
            "budget": t.budget,
            f"{measure}_km_median": km["median"],
            f"{measure}_km_ci95_lo": km["ci95"][0],
            f"{measure}_km_ci95_hi": km["ci95"][1],
            f"{measure}_rmst": km["rmst"],
            f"{measure}_rate": km["rate"],
            f"{measure}_mean": finishers["mean"],
            f"{measure}_median": finishers["median"],
            f"{measure}_iqm": finishers["iqm"],
            f"{measure}_ci95_lo": finishers["ci95"][0],
            f"{measure}_ci95_hi": finishers["ci95"][1],
        }
    return row


def table_rows(run: RunResults) -> list[dict[str, Any]]:
    """One row per unit (`survival.UNITS`) for a run."""
    agg = run.summary["aggregate"]
    env = run.summary["env"]
    cartpole = env.startswith("CartPole")
    shares = survival.source_shares(run)
    base = {
        "algo": run.algo,
        "preset": run.summary.get("preset", ""),
        "variant": run.summary.get("variant", ""),
        "env": env,
        "seeds": len(run.summary["seeds"]),
        "first_hit_sources": "; ".join(f"{s} {v:.0%}" for s, v in shares.items()),
        "iterations_to_first_hit_mean": agg["first_hit_iteration"]["mean"],
        "train_steps_total": run.summary["train_steps_total"],
        "wall_time_s": run.summary["wall_time_s"],
    }
    rows = []
    for unit in UNITS:
        paper_hit = PAPER_FIRST_HIT.get(run.algo) if cartpole and unit == "episodes" else None
        converged = PAPER_CONVERGED.get(run.algo) if cartpole and unit == "iterations" else None
        rows.append(
            base
            | {"unit": unit}
            | _km_row(run, unit)
            | {"paper_first_hit": paper_hit, "paper_converged_iteration": converged}
        )
    return rows


def number_cell(value: Any, digits: int = 0) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:,.{digits}f}"
    return str(value)


def _reached(row: dict, value: Any) -> str:
    """`value`, or '>B' where it was not reached within the row's budget B."""
    return f">{row['budget']:,.0f}" if value is None else f"{value:,.0f}"


def km_cell(row: dict, measure: str) -> str:
    """'median [lo, hi]' of the Kaplan-Meier estimate, '>B' where not reached."""
    median = row[f"{measure}_km_median"]
    lo, hi = row[f"{measure}_km_ci95_lo"], row[f"{measure}_km_ci95_hi"]
    return f"{_reached(row, median)} [{_reached(row, lo)}, {_reached(row, hi)}]"


def _paper(episodes: dict, iterations: dict) -> str:
    hit, converged = episodes["paper_first_hit"], iterations["paper_converged_iteration"]
    if hit is None and converged is None:
        return "–"
    if converged:
        return f"{number_cell(hit)} eps; ~{number_cell(converged)} it."
    return f"{number_cell(hit)} eps"


def table_markdown(rows: Sequence[dict]) -> str:
    """Episodes and iterations side by side, then restricted means, steps and finishers."""
    by_run: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        by_run.setdefault((r["algo"], r["preset"], r["variant"]), {})[r["unit"]] = r
    main = [
        "| algo | preset | variant | seeds | first hit: episodes, KM median [95% CI] | "
        "iterations | hit rate | solved: episodes | iterations | solved rate | "
        "first hits from | paper |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    extra = [
        "| algo | preset | variant | budget: episodes | iterations | steps | first hit: RMST "
        "episodes | RMST iterations | KM steps | solved: RMST episodes | RMST iterations | "
        "KM steps | finishers only: first hit mean episodes | solved mean episodes |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (algo, preset, variant), units in by_run.items():
        e, i, s = units["episodes"], units["iterations"], units["steps"]
        main.append(
            f"| {algo} | {preset} | {variant} | {e['seeds']} | {km_cell(e, 'first_hit')} | "
            f"{km_cell(i, 'first_hit')} | {e['first_hit_rate']:.0%} | {km_cell(e, 'solved')} | "
            f"{km_cell(i, 'solved')} | {e['solved_rate']:.0%} | {e['first_hit_sources'] or '–'} | "
            f"{_paper(e, i)} |"
        )
        extra.append(
            f"| {algo} | {preset} | {variant} | {e['budget']:,.0f} | {i['budget']:,.0f} | "
            f"{s['budget']:,.0f} | {number_cell(e['first_hit_rmst'])} | "
            f"{number_cell(i['first_hit_rmst'], 1)} | "
            f"{_reached(s, s['first_hit_km_median'])} | {number_cell(e['solved_rmst'])} | "
            f"{number_cell(i['solved_rmst'], 1)} | {_reached(s, s['solved_km_median'])} | "
            f"{number_cell(e['first_hit_mean'])} | {number_cell(e['solved_mean'])} |"
        )
    return "\n".join(main) + "\n\n" + "\n".join(extra) + "\n"


def comparisons(runs: Sequence[RunResults]) -> list[dict[str, Any]]:
    """Every pair of runs, on first hit and solved, in every unit (fewer is better).

    Both runs are censored at the smaller of their budgets in that unit, so a seed that got
    there only beyond the other run's budget counts as not getting there, like the other's.
    """
    results = []
    for a, b in combinations(runs, 2):
        for unit in UNITS:
            for measure in MEASURES:
                x, y = survival.times(a, measure, unit), survival.times(b, measure, unit)
                budget = min(x.budget, y.budget)
                stat = analysis.probability_of_improvement(x.events, y.events, budget=budget)
                results.append(
                    {
                        "measure": measure,
                        "unit": unit,
                        "a": plots.run_label(a),
                        "b": plots.run_label(b),
                        "budget": budget,
                        "p_a_fewer_episodes": stat["p_improvement"],
                        "ci95_lo": stat["ci95"][0],
                        "ci95_hi": stat["ci95"][1],
                        "mannwhitney_p": stat["p_value"],
                    }
                )
    return results


COMPARISON_COLUMNS = (
    "measure",
    "unit",
    "a",
    "b",
    "budget",
    "p_a_fewer_episodes",
    "ci95_lo",
    "ci95_hi",
    "mannwhitney_p",
)


def p_cell(r: dict) -> str:
    if r["p_a_fewer_episodes"] is None:
        return "–"
    return (
        f"{r['p_a_fewer_episodes']:.2f} [{r['ci95_lo']:.2f}, {r['ci95_hi']:.2f}], "
        f"p={r['mannwhitney_p']:.2g}"
    )


def comparisons_markdown(rows: Sequence[dict]) -> str:
    out = [
        "P(A < B): probability that a seed of A needs less (training episodes, iterations or "
        "env steps) than a seed of B to get there, ties counting half, with its 95% bootstrap "
        "CI and the two-sided Mann-Whitney U p-value. Both are censored at the smaller of their "
        "two budgets in that unit: a seed that did not get there within it counts as worst. "
        "Above 0.5 with a CI clear of 0.5: A is faster.\n",
        "| measure | A | B | episodes: P(A < B) [95% CI], p | iterations | env steps |",
        "|---|---|---|---|---|---|",
    ]
    cells: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        cells.setdefault((r["measure"], r["a"], r["b"]), {})[r["unit"]] = r
    for (measure, a, b), by_unit in cells.items():
        out.append(
            f"| {measure} | {a} | {b} | "
            + " | ".join(p_cell(by_unit[u]) if u in by_unit else "–" for u in UNITS)
            + " |"
        )
    return "\n".join(out) + "\n"


def csv_text(rows: Sequence[dict], columns: Sequence[str]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row[k] is None else row[k] for k in columns})
    return buffer.getvalue()


def survival_series(runs: Sequence[RunResults], unit: str) -> list[plots.SurvivalSeries]:
    series = []
    for run in runs:
        curves = {}
        for measure in MEASURES:
            t = survival.times(run, measure, unit)
            curves[measure] = analysis.km_curve(t.events, t.censored_at)
        series.append(
            plots.SurvivalSeries(
                label=plots.run_label(run),
                algo=run.algo,
                variant=run.summary.get("variant", ""),
                preset=run.summary.get("preset", ""),
                first_hit=curves["first_hit"],
                solved=curves["solved"],
                seeds=len(run.summary["seeds"]),
            )
        )
    return series


def report(run_dirs: Sequence[str | Path], out: str | Path) -> dict[str, Path]:
    """Write tables, comparisons, the verdict and figures for finished runs into `out`;
    return the paths. Reads results files only."""
    runs = [load_run(d) for d in run_dirs]
    if not runs:
        raise EvoacError("no run directories given")
    out = prepare_out_dir(Path(out))
    fig_dir = prepare_out_dir(out / "figures")
    rows = [row for run in runs for row in table_rows(run)]
    presets = sorted({r["preset"] for r in rows})
    env = rows[0]["env"]
    title = f"# evoac reproduce: {env}, preset(s) {', '.join(presets)}\n\n"
    paths = {
        "table.md": out / "table.md",
        "table.csv": out / "table.csv",
        "comparisons.md": out / "comparisons.md",
        "comparisons.csv": out / "comparisons.csv",
        "verdict.md": out / "verdict.md",
        "verdict.csv": out / "verdict.csv",
    }
    atomic_write(paths["table.md"], title + table_markdown(rows) + "\n" + DEFINITIONS + "\n")
    atomic_write(paths["table.csv"], csv_text(rows, TABLE_COLUMNS))
    judged = verdict.judge(runs)
    verdict_md = verdict.markdown(judged, len(runs[0].summary["seeds"]))
    pairs = comparisons(runs)
    atomic_write(paths["comparisons.md"], comparisons_markdown(pairs) + "\n" + verdict_md)
    atomic_write(paths["comparisons.csv"], csv_text(pairs, COMPARISON_COLUMNS))
    atomic_write(paths["verdict.md"], verdict_md)
    atomic_write(paths["verdict.csv"], csv_text(judged, verdict.COLUMNS))
    for run in runs:
        tag = f"{run.algo}-{run.summary.get('preset', '')}"
        if run.summary.get("variant"):
            tag += f"-{run.summary['variant']}"
        for x in ("episodes", "iterations"):
            path = fig_dir / f"{tag}-{x}.png"
            paths[f"{tag}-{x}"] = plots.learning_curve(run, path, x)
    paths["comparison"] = plots.comparison(runs, fig_dir / "comparison.png", log_x=True)
    for x in ("iterations", "steps"):
        paths[f"comparison-{x}"] = plots.comparison(runs, fig_dir / f"comparison-{x}.png", x)
    paths["first_hit"] = plots.first_hit_distribution(runs, fig_dir / "first-hit-distribution.png")
    for unit in UNITS:
        name = f"survival-{unit}"
        paths[name] = plots.survival(
            survival_series(runs, unit),
            fig_dir / f"{name}.png",
            f"training {unit}" if unit != "iterations" else unit,
            log_x=True,
            title=env,
        )
    return paths


DEFAULT_PRESETS = {"CartPole-v0": "paper,rlzoo", "MountainCar-v0": "paper,mountaincar,rlzoo"}
"""What `reproduce` runs without `preset`, per environment (else `paper`): the paper's
settings, beside rl-zoo's (the n-step A2C a field's baseline would run); on MountainCar, the
paper's settings fail as the paper says, beside the exploration presets."""
DEFAULT_BUDGETS = {"CartPole-v0": 10_000, "MountainCar-v0": 5_000}
"""The training-episode budget every algorithm of a `reproduce` shares, per environment (else
10,000): enough for the slowest method's seeds to mostly get there."""
DEFAULT_BUDGET = 10_000


def reproduce(
    env_id: str = "CartPole-v0",
    num_seeds: int = 100,
    out: str | Path = "runs/reproduce",
    preset: str | None = None,
    algorithms: Sequence[str] | None = None,
    max_episodes: int | None = None,
    early_stop: bool = True,
    progress: bool = True,
    overwrite: bool = False,
    variants: Sequence[str] = VARIANTS,
    max_steps: int | None = None,
) -> dict[str, Path]:
    """Train every algorithm (default `PAPER_ALGORITHMS`) with `preset` on `env_id`, then
    `report` into `out`.

    `preset` may list several, comma-separated (default: `DEFAULT_PRESETS` of the env, else
    `paper`); each algorithm runs each listed preset it has. An algorithm with none of the
    listed presets runs its `paper` preset (so `--preset mountaincar` puts the exploration
    presets beside the paper's baselines; the table's preset column says which ran); a preset
    no algorithm has is an error. Each preset runs in each of `variants` it can run (greedy
    or sampled candidate actions, `registry.variants`; A2C has one), in
    `out/runs/ALGO-PRESET-VARIANT`.

    Every run of a preset counted in episodes gets the same training-episode budget
    (`max_episodes`, default `DEFAULT_BUDGETS`) and is evaluated after every iteration, so that
    first hit and solved are measured alike in episodes and in iterations. A preset counted in
    env steps (`rlzoo`) runs its own step budget (`max_steps`, default the preset's, rl-zoo's
    `n_timesteps`), evaluated at `STEP_EVAL_MARKS` marks; the tables give every run in steps
    too. With `early_stop` (default) a seed stops
    once it has hit and solved, which keeps A2C's per-iteration evaluations affordable; first
    hit and solved do not depend on it, and figures show how many seeds remain.
    A run already in `out` with the same settings is reused (finished) or resumed (killed);
    `overwrite` retrains it. While one run trains, the next one's program compiles in a
    background thread (`evoac.runner.compile_ahead`; its summary's `compiled_ahead_s`).
    """
    from evoac.algorithms.registry import build_config
    from evoac.runner import RunConfig

    get_env_spec(env_id)
    for variant in variants:
        if variant not in VARIANTS:
            raise EvoacError(
                f"--variants {variant!r} is not allowed; expected greedy, sampled or both"
            )
    if not variants:
        raise EvoacError("--variants is empty; expected greedy, sampled or both")
    budget = max_episodes or DEFAULT_BUDGETS.get(env_id, DEFAULT_BUDGET)
    preset = preset or DEFAULT_PRESETS.get(env_id, "paper")
    wanted = [name.strip() for name in preset.split(",") if name.strip()]
    algorithms = PAPER_ALGORITHMS if algorithms is None else algorithms
    entries = [get_entry(a) for a in algorithms]
    known = sorted({name for entry in entries for name in entry.presets})
    for name in wanted or [preset]:
        if not any(name in entry.presets for entry in entries):
            raise EvoacError(
                f"preset {name!r} is not defined for any of {', '.join(algorithms)}; "
                f"presets: {', '.join(known)}"
            )
    jobs = []  # (RunConfig, algorithm config, run directory)
    out = Path(out)
    for entry in entries:
        for name in [name for name in wanted if name in entry.presets] or ["paper"]:
            base = build_config(entry.name, name, env_id=env_id)
            own = registry.variants(entry.name, base)
            steps = registry.default_budget(entry.name, name, env_id)[1]
            if steps:  # a preset counted in steps: its step budget, evaluated at marks
                steps = max_steps or steps
                counted = {"max_episodes": 0, "max_steps": steps, "eval_marks": STEP_EVAL_MARKS}
            else:
                counted = {"max_episodes": budget, "eval_every": 1}  # after every iteration
            for variant in [v for v in variants if v in own] or own[:1]:
                overrides = registry.variant_overrides(entry.name, base, variant)
                run = RunConfig(
                    algo=entry.name,
                    env_id=env_id,
                    preset=name,
                    num_seeds=num_seeds,
                    early_stop=early_stop,
                    **counted,
                )
                config = build_config(entry.name, name, overrides, env_id)
                jobs.append((run, config, out / "runs" / f"{entry.name}-{name}-{variant}"))
    stats = f"preset {preset}, budget {budget:,} episodes"
    train_jobs(jobs, out, f"reproduce {env_id}", stats, progress=progress, overwrite=overwrite)
    run_dirs = [run_dir for _, _, run_dir in jobs]
    paths = report(run_dirs, out)
    _write_manifest(out, env_id, preset, num_seeds, run_dirs)
    return paths


def train_jobs(
    jobs: Sequence[tuple[Any, Any, Path]],
    out: Path,
    title: str,
    stats: str,
    *,
    progress: bool = True,
    overwrite: bool = False,
) -> None:
    """Train `jobs` (RunConfig, algorithm config, run directory) one after the other into
    `out`, reusing or resuming runs already there (`overwrite`: retraining them), each next
    program compiling while the run before it trains."""
    from evoac.runner import Trainer, compile_ahead, make_progress, train

    for run, config, _ in jobs:  # every budget and seed list checked before anything is written
        Trainer(run, config)
    if not overwrite:
        _check_reusable(out, list(jobs))
    out = prepare_out_dir(out)
    prepare_out_dir(out / "runs")
    bar = make_progress() if progress else None
    if bar is not None:
        bar.start()
        overall = bar.add_task(title, total=len(jobs), stats=stats)
    try:
        ahead = None
        for i, (run, config, run_dir) in enumerate(jobs):
            if ahead is not None:
                ahead.join()  # compiled now, and not twice
                ahead = None
            if i + 1 < len(jobs):
                # The next run compiles (one core) while this one trains; a run that is
                # already there may be finished and need no program.
                next_run, next_config, next_dir = jobs[i + 1]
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
            if bar is not None:
                bar.advance(overall)
    finally:
        if bar is not None:
            bar.stop()


def _check_reusable(out: Path, jobs: list[tuple[Any, Any, Path]]) -> None:
    """Refuse, touching nothing, an `out` holding runs with other settings than `jobs`: say
    what is there and keep it (only `--overwrite` replaces it, and says so)."""
    for run, config, run_dir in jobs:
        if not existing_run_files(run_dir):
            continue
        there = inspect_run(run_dir, label="--out")
        if config_digest(there.record) == config_digest(config_record(run, config)):
            continue
        manifest = out / "reproduce.json"
        finished = manifest.is_file()
        seeds = json.loads(manifest.read_text())["seeds"] if finished else there.run.num_seeds
        changes = [
            f"{label} {getattr(there.run, name)} there, {getattr(run, name)} here"
            for name, label in (
                ("num_seeds", "--seeds"),
                ("max_episodes", "--max-episodes"),
                ("max_steps", "--max-steps"),
            )
            if getattr(there.run, name) != getattr(run, name)
        ] or ["other settings"]
        raise EvoacError(
            f"--out {str(out)!r} holds {'a finished' if finished else 'an unfinished'} "
            f"{seeds}-seed reproduce of {there.run.env_id} ({', '.join(changes)}); give "
            "another --out to keep it (--overwrite would delete its runs and retrain them)"
        )


def _write_manifest(
    out: Path, env_id: str, preset: str, num_seeds: int, run_dirs: list[Path]
) -> None:
    manifest = {
        "env": env_id,
        "preset": preset,
        "seeds": num_seeds,
        "runs": [str(p.relative_to(out)) for p in run_dirs],
    }
    atomic_write(out / "reproduce.json", json.dumps(manifest, indent=2))
