"""The summary of a run (summary.json): each seed's first hit, solve and spending, the
aggregate over seeds, and how the run was laid out and how long it took."""

from __future__ import annotations

import jax
import numpy as np

from evoac import analysis
from evoac.envs import EnvSpec
from evoac.registry import candidate_actions, variants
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
