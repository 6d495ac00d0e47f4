"""The small sweep that chose each algorithm's `tuned` preset.

    python scripts/sweep_presets.py [--algos a2c,es] [--seeds 16] [--env CartPole-v0]

For every algorithm it trains each point of a small grid (seeds 1000.. so the tuned choice is
not fitted to the seeds `reproduce` reports on, which start at 0) and ranks the points by
the mean training episodes to first hit, counting a seed that never hit as the whole budget,
then by solved rate. It prints a table per algorithm and writes scripts/sweeps/ALGO.md. The winners
are copied by hand into the `tuned` presets in src/evoac/registry.py.
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import evoac

GRIDS: dict[str, dict[str, list]] = {
    "a2c": {
        "actor_lr": [0.003, 0.01, 0.03],
        "critic_lr": [0.01, 0.03],
        "normalize_advantages": [False, True],
    },
    "es": {
        "learning_rate": [0.001, 0.01, 0.03],
        "noise_std": [0.1, 0.3],
        "fitness_shaping": ["zscore", "centered_rank"],
    },
    "es-best": {
        "noise_std": [0.1, 0.3, 1.0],
        "keep_parent": [False, True],
        "population_size": [20, 50],
    },
    "vanilla-ea2c": {
        "actor_lr": [0.01, 0.03],
        "learning_rate": [0.001, 0.01],
        "es_update": ["weighted", "best"],
    },
    "ea2c": {"population_size": [10, 20, 50], "a2c_episodes": [2, 5], "noise_std": [0.03, 0.1]},
}
SWEEP_FIRST_SEED = 1000


def score(summary: dict) -> tuple[float, float]:
    """(censored mean episodes to first hit, -solved rate): lower is better."""
    budget = summary["max_episodes"]
    hits = [p["first_hit_episodes"] for p in summary["per_seed"]]
    censored = sum(budget if h is None else h for h in hits) / len(hits)
    return censored, -summary["aggregate"]["solved_rate"]


def sweep(algo: str, env: str, seeds: int) -> list[tuple[dict, dict]]:
    from evoac.registry import build_config, get_entry
    from evoac.runner import RunConfig, train

    entry = get_entry(algo)
    grid = {
        k: v
        for k, v in GRIDS[algo].items()
        if k in {f for f in entry.config_cls.__dataclass_fields__}
    }
    results = []
    for values in itertools.product(*grid.values()):
        overrides = dict(zip(grid, values, strict=True))
        config = build_config(algo, "paper", overrides)
        run = RunConfig(
            algo=algo,
            env_id=env,
            seed=SWEEP_FIRST_SEED,
            num_seeds=seeds,
            max_episodes=entry.default_max_episodes,
            early_stop=True,
        )
        summary = train(run, config, progress=False)
        results.append((overrides, summary))
        censored, neg_solved = score(summary)
        print(
            f"  {algo} {overrides}: censored first hit {censored:.0f}, solved {-neg_solved:.0%}",
            flush=True,
        )
    return sorted(results, key=lambda r: score(r[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default=",".join(GRIDS))
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--env", default="CartPole-v0")
    args = parser.parse_args()
    evoac.configure_jax()  # as `evoac train` runs: a CPU device per core, evoac's XLA flags
    out_dir = Path(__file__).with_name("sweeps")
    out_dir.mkdir(exist_ok=True)
    for algo in args.algos.split(","):
        print(f"{algo}:", flush=True)
        start = time.perf_counter()
        ranked = sweep(algo, args.env, args.seeds)
        lines = [
            f"# {algo}: preset sweep on {args.env}, {args.seeds} seeds from {SWEEP_FIRST_SEED}\n",
            "| overrides of `paper` | censored first hit | first-hit rate | solved rate |",
            "|---|---:|---:|---:|",
        ]
        for overrides, summary in ranked:
            censored, _ = score(summary)
            agg = summary["aggregate"]
            rates = f"{agg['first_hit_rate']:.0%} | {agg['solved_rate']:.0%}"
            lines.append(f"| `{overrides}` | {censored:.0f} | {rates} |")
        lines.append(f"\nBest: `{ranked[0][0]}`. Sweep time {time.perf_counter() - start:.0f} s.\n")
        (out_dir / f"{algo}.md").write_text("\n".join(lines))
        print(f"  best: {ranked[0][0]}; wrote {out_dir / (algo + '.md')}", flush=True)


if __name__ == "__main__":
    main()
