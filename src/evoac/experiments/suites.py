"""Suites: several algorithms on several environments at equal env steps, in one command.

`evoac reproduce --suite eppo` trains every algorithm of the suite on each of its environments
with the same step budget and seeds per environment, then writes per environment the table
(Kaplan-Meier and IQM statistics of first hit and solved in env steps, final returns), the
pairwise P(improvement) with CIs and figures of return against env steps; `report_suite`
redraws them from results files. A suite is data (`Suite`, `SuiteEnv`): its environments are
a list, and one that is not available here is an error naming it, never skipped.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path
from typing import Any

from evoac import analysis
from evoac.algorithms.registry import build_config, get_entry, resolve_preset
from evoac.analysis import RunResults, load_run, plots
from evoac.envs import get_env_spec, make_env
from evoac.errors import EvoacError
from evoac.experiments.reproduce import (
    DEFINITIONS,
    comparisons,
    csv_text,
    km_cell,
    number_cell,
    p_cell,
    survival_series,
    table_rows,
    train_jobs,
)
from evoac.runner import atomic_write, prepare_out_dir


@dataclass(frozen=True)
class SuiteEnv:
    """One environment of a suite: its seeds and step budget (every algorithm the same), the
    presets that differ from each algorithm's own on it, and how often to evaluate."""

    env_id: str
    num_seeds: int
    max_steps: int
    presets: Mapping[str, str] = field(default_factory=dict)
    eval_steps: int = 25_000
    """The policy is evaluated (100 greedy episodes) about every this many env steps: after
    the whole iterations that spend at least it (`step_range`'s fewest steps)."""
    baselines: tuple[tuple[str, str], ...] = ()
    """(algorithm, preset) runs beside the suite's, at the same seeds and step budget: the
    plain learner with the field's settings, where they exist for the env."""


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    algorithms: tuple[str, ...]
    envs: tuple[SuiteEnv, ...]


EPPO = Suite(
    name="eppo",
    description="PPO beside its two hybrids (vanilla-eppo, eppo) at equal env steps",
    algorithms=("ppo", "vanilla-eppo", "eppo"),
    envs=(
        # About 1 min of training and 1 of compiling per algorithm at 10 seeds (eppo: 50k
        # env steps/s steady here).
        SuiteEnv(
            "MountainCarContinuous-v0",
            num_seeds=10,
            max_steps=300_000,
            # PPO as CleanRL sets it up, which the hybrids' exploration is measured against.
            presets={"ppo": "cleanrl", "vanilla-eppo": "mountaincar", "eppo": "mountaincar"},
            baselines=(("ppo", "rlzoo"),),  # rl-zoo's: gSDE, normalisation
        ),
        # Sized for 2-3 minutes per algorithm (compiling 15-50 s a Brax program on CPU), by
        # estimate: not yet measured in this tree, which lacks the Brax environments.
        SuiteEnv("brax/inverted_pendulum", num_seeds=5, max_steps=200_000, eval_steps=20_000),
        SuiteEnv("brax/hopper", num_seeds=3, max_steps=200_000, eval_steps=50_000),
    ),
)
SUITES = {suite.name: suite for suite in (EPPO,)}
"""The suites `reproduce --suite` runs; the whole of `eppo` is meant to take under 20
minutes on a 2-core CPU."""


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise EvoacError(f"--suite {name!r} is unknown; valid suites: {', '.join(SUITES)}")
    return SUITES[name]


def selected_envs(suite: Suite, envs: Sequence[str] | str | None) -> list[SuiteEnv]:
    """The suite's environments, or those of them `envs` names (a list, or comma-separated;
    in the suite's order); a name the suite lacks, or an environment that is not available
    here, is an error."""
    if isinstance(envs, str):
        envs = [name.strip() for name in envs.split(",") if name.strip()]
    ids = [env.env_id for env in suite.envs]
    for name in envs or ():
        if name not in ids:
            raise EvoacError(
                f"--envs {name!r} is not in suite {suite.name}; its environments: {', '.join(ids)}"
            )
    chosen = [env for env in suite.envs if not envs or env.env_id in envs]
    for env in chosen:
        try:
            get_env_spec(env.env_id)
        except EvoacError as err:
            raise EvoacError(
                f"suite {suite.name} needs {env.env_id}, which is not available here ({err}); "
                f"restrict the suite with --envs (its environments: {', '.join(ids)})"
            ) from None
    return chosen


def eval_every(algo: Any, eval_steps: int) -> int:
    """`RunConfig.eval_every` (episodes) that evaluates `algo` after the whole iterations that
    spend at least `eval_steps` env steps."""
    iterations = max(1, -(-eval_steps // algo.step_range[0]))
    return iterations * algo.episodes_per_iteration


def suite_jobs(
    suite: Suite, env: SuiteEnv, out: Path, num_seeds: int | None, max_steps: int | None
) -> list[tuple[Any, Any, Path]]:
    """(RunConfig, algorithm config, run directory) of every algorithm on `env`, then of its
    baselines."""
    from evoac.runner import RunConfig

    jax_env, env_params, spec = make_env(env.env_id)
    steps = max_steps or env.max_steps
    jobs = []
    runs = [(name, env.presets.get(name)) for name in suite.algorithms] + list(env.baselines)
    for name, preset in runs:
        preset = preset or resolve_preset(name, "paper", env.env_id)
        config = build_config(name, preset, env_id=env.env_id)
        algo = get_entry(name).build(config, jax_env, env_params, spec.horizon)
        run = RunConfig(
            algo=name,
            env_id=env.env_id,
            preset=preset,
            num_seeds=num_seeds or env.num_seeds,
            max_episodes=0,
            max_steps=steps,
            eval_every=eval_every(algo, min(env.eval_steps, steps)),
        )
        jobs.append((run, config, out / "runs" / f"{name}-{preset}"))
    return jobs


def run_suite(
    name: str,
    out: str | Path = "runs/suite",
    envs: Sequence[str] | str | None = None,
    num_seeds: int | None = None,
    max_steps: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Train suite `name` (on `envs` of it, default all; seeds and step budget per env from
    the suite unless given) into `out/ENV/`, then `report_suite`; returns the paths written."""
    suite = get_suite(name)
    chosen = selected_envs(suite, envs)
    out = Path(out)
    plan = [(env, suite_jobs(suite, env, out / _slug(env.env_id), num_seeds, max_steps))
            for env in chosen]  # fmt: skip
    for env, jobs in plan:
        run = jobs[0][0]
        stats = f"{run.num_seeds} seeds, {run.max_steps:,} steps each"
        env_out = out / _slug(env.env_id)
        train_jobs(jobs, env_out, f"suite {name}: {env.env_id}", stats, progress=progress,
                   overwrite=overwrite)  # fmt: skip
    run_dirs = {env.env_id: [d for _, _, d in jobs] for env, jobs in plan}
    atomic_write(
        prepare_out_dir(out) / "suite.json",
        json.dumps({"suite": name,  # run directories relative to `out`, so that it can move
                    "runs": {k: [str(d.relative_to(out)) for d in v] for k, v in run_dirs.items()}},
                   indent=2),
    )  # fmt: skip
    return report_suite(run_dirs, out, suite.description)


def report_suite_dir(suite_dir: str | Path, out: str | Path) -> dict[str, Path]:
    """`report_suite` of the suite that `run_suite` trained into `suite_dir` (its suite.json)."""
    suite_dir = Path(suite_dir)
    record = json.loads((suite_dir / "suite.json").read_text())
    runs = {env: [suite_dir / d for d in dirs] for env, dirs in record["runs"].items()}
    return report_suite(runs, out, get_suite(record["suite"]).description)


def _slug(env_id: str) -> str:
    return env_id.replace("/", "-")


STEPS_DEFINITIONS = (
    "Every algorithm of an environment trains the same seeds for the same env-step budget; "
    "times are in training env steps (every step an algorithm took to decide an update, ES "
    "and selection episodes included), at the end of the iteration that got there. Solved is "
    "read at the policy's evaluations, which come after the whole iterations that spend the "
    "suite's evaluation interval. Final return: the last evaluation (100 greedy episodes) of "
    "each seed, or the one that solved it where the seed stopped there; IQM and its 95% "
    "bootstrap CI over seeds. "
)


def steps_table(rows: Sequence[dict], finals: Mapping[str, dict]) -> str:
    """The reproduce table's statistics in env steps, one line per run (`table_rows`' steps
    rows), with the final evaluation returns `finals` (label -> `analysis.describe`)."""
    out = [
        "| algo | preset | seeds | budget: steps | first hit: steps, KM median [95% CI] | "
        "RMST | hit rate | solved: steps, KM median [95% CI] | RMST | solved rate | "
        "final return: IQM [95% CI] | mean | wall s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        final = finals[row["label"]]
        lo, hi = final["ci95"]
        out.append(
            f"| {row['algo']} | {row['preset']} | {row['seeds']} | {row['budget']:,.0f} | "
            f"{km_cell(row, 'first_hit')} | {number_cell(row['first_hit_rmst'])} | "
            f"{row['first_hit_rate']:.0%} | {km_cell(row, 'solved')} | "
            f"{number_cell(row['solved_rmst'])} | {row['solved_rate']:.0%} | "
            f"{number_cell(final['iqm'], 1)} [{number_cell(lo, 1)}, {number_cell(hi, 1)}] | "
            f"{number_cell(final['mean'], 1)} | {number_cell(row['wall_time_s'])} |"
        )
    return "\n".join(out) + "\n"


def report_suite(
    run_dirs: Mapping[str, Sequence[str | Path]], out: str | Path, description: str = ""
) -> dict[str, Path]:
    """Per environment (`run_dirs`: env id -> its runs), into `out/ENV/`: `table.md` and
    `table.csv`, `comparisons.md` and `.csv` (env steps), figures of return against env steps
    and of the fraction solved; `out/suite.md` joins the tables. Reads results files only."""
    out = prepare_out_dir(Path(out))
    paths: dict[str, Path] = {}
    joined = [f"# evoac reproduce --suite: {description}\n"]
    for env_id, dirs in run_dirs.items():
        runs = [load_run(d) for d in dirs]
        env_out = prepare_out_dir(out / _slug(env_id))
        fig_dir = prepare_out_dir(env_out / "figures")
        rows = [r | {"label": plots.run_label(run)} for run in runs for r in table_rows(run)
                if r["unit"] == "steps"]  # fmt: skip
        finals = {plots.run_label(run): _finals(run) for run in runs}
        table = steps_table(rows, finals)
        pairs = [p for p in comparisons(runs) if p["unit"] == "steps"]
        text = f"## {env_id}\n\n{table}\n{_comparisons_steps(pairs)}\n{_final_comparisons(runs)}"
        paths[f"{env_id}/table.md"] = env_out / "table.md"
        atomic_write(env_out / "table.md", text + "\n" + STEPS_DEFINITIONS + DEFINITIONS + "\n")
        paths[f"{env_id}/table.csv"] = env_out / "table.csv"
        atomic_write(env_out / "table.csv", csv_text(rows, [*rows[0]]))
        paths[f"{env_id}/comparisons.csv"] = env_out / "comparisons.csv"
        atomic_write(env_out / "comparisons.csv", csv_text(pairs, [*pairs[0]]) if pairs else "")
        paths[f"{env_id}/comparison-steps"] = plots.comparison(
            runs, fig_dir / "comparison-steps.png", "steps"
        )
        paths[f"{env_id}/survival-steps"] = plots.survival(
            survival_series(runs, "steps"), fig_dir / "survival-steps.png",
            "training steps", log_x=False, title=env_id,
        )  # fmt: skip
        joined.append(text)
    atomic_write(out / "suite.md", "\n".join(joined) + "\n" + STEPS_DEFINITIONS + "\n")
    paths["suite.md"] = out / "suite.md"
    return paths


def _finals(run: RunResults) -> dict:
    return analysis.describe([p["final_eval_return"] for p in run.summary["per_seed"]])


def _final_comparisons(runs: Sequence[RunResults]) -> str:
    """P(a seed of A ends with a higher final evaluation return than a seed of B), every pair:
    the comparison that remains where an env has no solve score."""
    out = [
        "P(A > B) on final return: probability that a seed of A ends with a higher final "
        "evaluation return than a seed of B, ties half, with its 95% bootstrap CI and the "
        "Mann-Whitney U p-value.\n",
        "| A | B | P(A > B) [95% CI], p |",
        "|---|---|---|",
    ]
    for a, b in combinations(runs, 2):
        # Higher is better: negated, the returns read as "fewer" for the shared statistic.
        x, y = ([-p["final_eval_return"] for p in r.summary["per_seed"]] for r in (a, b))
        stat = analysis.probability_of_improvement(x, y)
        cell = p_cell(
            {
                "p_a_fewer_episodes": stat["p_improvement"],
                "ci95_lo": stat["ci95"][0],
                "ci95_hi": stat["ci95"][1],
                "mannwhitney_p": stat["p_value"],
            }
        )
        out.append(f"| {plots.run_label(a)} | {plots.run_label(b)} | {cell} |")
    return "\n".join(out) + "\n"


def _comparisons_steps(pairs: Sequence[dict]) -> str:
    out = [
        "P(A < B): probability that a seed of A needs fewer env steps than a seed of B to get "
        "there, ties half, censored at the common budget, with its 95% bootstrap CI and the "
        "Mann-Whitney U p-value.\n",
        "| measure | A | B | P(A < B) [95% CI], p |",
        "|---|---|---|---|",
    ]
    out += [f"| {p['measure']} | {p['a']} | {p['b']} | {p_cell(p)} |" for p in pairs]
    return "\n".join(out) + "\n"
