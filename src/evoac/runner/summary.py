"""The summary of a run (summary.json): each seed's first hit, solve and spending, the
aggregate over seeds, and how the run was laid out and how long it took."""

from __future__ import annotations

import jax
import numpy as np

from evoac import analysis
from evoac.algorithms.registry import candidate_actions, variants
from evoac.envs import EnvSpec
from evoac.runner.compile import Trainer
from evoac.runner.history import History
from evoac.runner.program import SeedCarry


def build_summary(
    trainer: Trainer, carries: SeedCarry, history: History, wall: float, compile_s: float
) -> dict:
    """The summary of a run whose last carries are `carries` (summary.json); marks each seed's
    solve in `history`. `wall` and `compile_s` are its seconds in all and compiling."""
    spec: EnvSpec = trainer.spec
    host = jax.tree.map(np.asarray, carries)
    per_seed = []
    history.mark_solved(trainer.seeds, spec.solve_score)
    for s, seed in enumerate(trainer.seeds):
        if host.diverged[s]:
            status = "diverged"
        elif history.solved.get(seed) is not None:
            status = "solved"
        else:
            status = "budget"
        hit = history.first_hit_detail.get(seed, {})
        solve = history.solved_detail.get(seed, {})
        per_seed.append(
            {
                "seed": seed,
                "first_hit_episodes": history.first_hit.get(seed),
                "first_hit_iteration": history.first_hit_iteration.get(seed),
                "first_hit_steps": hit.get("steps"),
                "first_hit_episodes_lower": hit.get("episodes_lower"),
                "first_hit_steps_lower": hit.get("steps_lower"),
                "first_hit_source": hit.get("source"),
                "solved_episodes": history.solved.get(seed),
                "solved_iteration": solve.get("iteration"),
                "solved_steps": solve.get("steps"),
                "final_eval_return": history.final_eval.get(seed),
                "train_episodes": int(host.train_episodes[s]),
                "train_steps": int(host.train_steps[s]),
                "eval_episodes": int(host.eval_episodes[s]),
                "iterations": int(host.iteration[s]),
                "status": status,
                "diverged_iteration": int(host.diverged_iteration[s]) if host.diverged[s] else None,
            }
        )
    first_hits = [p["first_hit_episodes"] for p in per_seed]
    solves = [p["solved_episodes"] for p in per_seed]
    steps_total = int(sum(p["train_steps"] for p in per_seed))
    train_wall = max(wall - compile_s, 1e-9)
    return {
        "algo": trainer.run.algo,
        "env": trainer.run.env_id,
        "preset": trainer.run.preset,
        "variant": candidate_actions(trainer.run.algo, trainer.algo_config),
        "variants": list(variants(trainer.run.algo, trainer.algo_config)),
        "seeds": trainer.seeds,
        "threshold": spec.threshold,
        "solve_score": spec.solve_score,
        "max_episodes": trainer.run.max_episodes,
        "max_steps": trainer.run.max_steps,
        "episodes_per_iteration": trainer.episodes_per_iteration,
        "iterations_per_evaluation": trainer.iterations_per_block,
        "episode_sources": list(trainer.episode_sources),
        "per_seed": per_seed,
        "aggregate": {
            "first_hit_episodes": analysis.describe(first_hits),
            "first_hit_iteration": analysis.describe([p["first_hit_iteration"] for p in per_seed]),
            "first_hit_rate": analysis.rate(first_hits),
            "solved_episodes": analysis.describe(solves),
            "solved_rate": analysis.rate(solves),
            "diverged": int(sum(p["status"] == "diverged" for p in per_seed)),
        },
        "wall_time_s": wall,
        "compile_time_s": compile_s,
        "compiled_ahead_s": trainer.compiled_ahead_s,  # compiled before the run, not in its wall
        "confirm_episodes": trainer.confirm_episodes,
        "devices": trainer.num_devices,
        "seed_group": trainer.seed_group,
        "eval_group": trainer.eval_group,
        "train_steps_total": steps_total,
        "eval_episodes_total": int(sum(p["eval_episodes"] for p in per_seed)),
        "steps_per_s": steps_total / train_wall,
    }


def summary_lines(summary: dict) -> list[str]:
    """What `evoac train` prints of a finished run's summary: who got there, the time and
    rates, any diverged seeds."""
    agg = summary["aggregate"]
    n = len(summary["seeds"])
    lines = [
        f"{summary['algo']} on {summary['env']}, {n} seeds: "
        f"{_reached('first hit', agg['first_hit_episodes'], n)}; "
        f"{_reached('solved', agg['solved_episodes'], n)}",
        _time_and_rates(summary),
    ]
    diverged = [p for p in summary["per_seed"] if p["status"] == "diverged"]
    if diverged:
        shown = ", ".join(
            f"{p['seed']} at iteration {p['diverged_iteration']}" for p in diverged[:5]
        )
        more = f" and {len(diverged) - 5} more" if len(diverged) > 5 else ""
        others = "; the others trained on" if len(diverged) < n else ""
        lines.append(
            f"diverged: {len(diverged)} of {n} seeds (seed {shown}{more}), each frozen at its "
            f"last finite parameters{others}"
        )
    return lines


def _reached(what: str, episodes: dict, num_seeds: int) -> str:
    """`what: K of N seeds, mean E episodes [95% CI lo, hi]` over the seeds that got there."""
    if not episodes["n"]:
        return f"{what}: none of {num_seeds} seeds within the budget"
    lo, hi = episodes["ci95"]
    ci = f" [95% CI {lo:.0f}, {hi:.0f}]" if lo is not None else ""
    return (
        f"{what}: {episodes['n']} of {num_seeds} seeds, "
        f"mean {episodes['mean']:.1f} training episodes{ci}"
    )


def _time_and_rates(summary: dict) -> str:
    """Wall and compile time, and the rate of training steps with and without compiling, as
    benchmarks/README.md defines steady steps/s (wall time minus compile time)."""
    wall, compile_s = summary["wall_time_s"], summary["compile_time_s"]
    line = f"{wall:.1f} s wall, {compile_s:.1f} s of it compiling"
    if "batch" in summary:  # the times of the whole batch; the rates are this trial's share
        line += f" (the batch's, shared by its {summary['batch']['trials']} trials)"
    steps = summary.get("train_steps_total")
    if steps is None:  # a summary.json from before it was recorded
        return f"{line}; {_rate(summary['steps_per_s'])} env steps/s steady (compile excluded)"
    return (
        f"{line}; {steps:,} training env steps over all {len(summary['seeds'])} seeds: "
        f"{_rate(summary['steps_per_s'])} steps/s steady (compile excluded), "
        f"{_rate(steps / max(wall, 1e-9))} steps/s over the whole wall time"
    )


def _rate(per_s: float) -> str:
    if per_s >= 1e6:
        return f"{per_s / 1e6:.2f}M"
    if per_s >= 1e4:
        return f"{per_s / 1e3:.1f}k"
    return f"{per_s:,.0f}"
