"""benchmarks/baselines.md: evoac's `rlzoo` presets against SB3 with the same settings here and
against rl-baselines3-zoo's published figures, per algorithm and env.

    python benchmarks/baselines.py train --seeds 100            # evoac's cells (resumable)
    /path/to/sb3-venv/bin/python benchmarks/baselines_sb3.py --all   # SB3's (hours; data here)
    python benchmarks/baselines.py table --out benchmarks/baselines.md

One protocol on both sides: the rl-zoo settings (`benchmarks/rlzoo.toml`, evoac's `rlzoo`
presets), rl-zoo's `n_timesteps` as the env-step budget, no early stop, deterministic
(greedy) evaluations of 100 episodes at 20 evenly spaced marks (evoac: `eval_marks = 20`,
after the whole iterations that can spend at most budget/20 steps; its solved steps are
rounded up to the mark grid), the last one at
the end of the budget; raw returns, observation statistics frozen. Final return: that last
evaluation's mean, per seed. Solved: the final evaluation at or above the env's solve score;
steps to solved: the first mark whose evaluation reached it (Kaplan-Meier, censored at the
budget). SB3's per-seed results are data (`benchmarks/baselines/sb3/*.json`); evoac's runs go to
`--runs` (not committed) and are read back by `table`.

Target of a cell, fixed before the runs: evoac's median final return not below SB3's median by
more than the margin, 10% of the gap between a random policy's mean return (100 episodes, seed 0)
and the solve score; and where SB3's median reaches rl-zoo's published mean minus its std,
evoac's median does too.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
RLZOO = HERE / "rlzoo.toml"
SB3_DIR = HERE / "baselines" / "sb3"
MARKS = 20
EVAL_EPISODES = 100
SOLVE_SCORES = {
    "CartPole-v1": 475.0,
    "Acrobot-v1": -100.0,
    "MountainCar-v0": -110.0,
    "Pendulum-v1": -200.0,
    "MountainCarContinuous-v0": 90.0,
}


def cells() -> list[tuple[str, str, dict]]:
    """`(algo, env, rl-zoo entry)` of every cell, from benchmarks/rlzoo.toml."""
    data = tomllib.loads(RLZOO.read_text())
    return [
        (algo, env, entry)
        for algo in ("ppo", "a2c", "ars")
        for env, entry in data.get(algo, {}).items()
        if env in SOLVE_SCORES
    ]


def fail(message: str) -> None:
    """Bad input: one line, exit 2."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def pick(names: str | None, allowed: list[str], flag: str) -> list[str]:
    if not names:
        return allowed
    chosen = [name.strip() for name in names.split(",") if name.strip()]
    for name in chosen:
        if name not in allowed:
            fail(f"{flag} {name!r} is not one of {', '.join(allowed)}")
    return chosen


# ---- evoac's side ---------------------------------------------------------------------------


def train_cell(algo: str, env: str, budget: int, seeds: int, out: Path) -> None:
    """evoac's `rlzoo` preset of `algo` on `env`, `seeds` seeds, into `out` (resumed if there)."""
    from evoac.api import configure, train_configured

    done = out / "summary.json"
    if done.exists() and len(json.loads(done.read_text())["per_seed"]) >= seeds:
        print(f"{algo} {env}: done ({out})")
        return
    settings = {
        "env_id": env, "preset": "rlzoo", "num_seeds": seeds, "max_episodes": 0,
        "max_steps": budget, "early_stop": False, "eval_episodes": EVAL_EPISODES,
        "confirm_episodes": 0,
    }  # fmt: skip
    run, config = configure(algo, settings | {"eval_marks": MARKS})
    train_configured(run, config, out, progress=True, overwrite=done.exists())


def evoac_results(run_dir: Path, budget: int) -> dict | None:
    """Per-seed final returns and steps to solved (rounded up to the mark grid) of a run."""
    path = run_dir / "summary.json"
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    grid = budget / MARKS
    steps = [
        None
        if s["solved_steps"] is None
        else min(budget, math.ceil(s["solved_steps"] / grid) * grid)
        for s in summary["per_seed"]
    ]
    return {"final": [s["final_eval_return"] for s in summary["per_seed"]], "solved_steps": steps}


# ---- SB3's side -----------------------------------------------------------------------------


def sb3_results(algo: str, env: str, score: float) -> dict | None:
    files = sorted(SB3_DIR.glob(f"{algo}__{env}__seed*.json"))
    if not files:
        return None
    runs = [json.loads(f.read_text()) for f in files]
    steps = []
    for run in runs:
        reached = [m["mark"] for m in run["marks"] if m["mean_return"] >= score]
        steps.append(reached[0] if reached else None)
    return {
        "final": [run["final_mean"] for run in runs],
        "solved_steps": steps,
        "versions": runs[0]["versions"],
    }


def random_return(env: str, episodes: int = 100) -> float:
    """A uniformly random policy's mean return on Gymnasium's `env` (seed 0)."""
    import gymnasium

    envs = gymnasium.make(env)
    envs.action_space.seed(0)
    total = 0.0
    for episode in range(episodes):
        envs.reset(seed=episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    return total / episodes


# ---- the table ------------------------------------------------------------------------------


def stats_cell(result: dict | None, budget: int, score: float) -> dict | None:
    from evoac.analysis import bootstrap_ci, km_summary, rate_ci

    if result is None:
        return None
    final = np.asarray(result["final"], float)
    solved = int((final >= score).sum())
    km = km_summary(result["solved_steps"], budget)
    return {
        "n": len(final),
        "mean": float(final.mean()),
        "mean_ci": bootstrap_ci(final),
        "median": float(np.median(final)),
        "median_ci": bootstrap_ci(final, np.median),
        "solved": solved,
        "solved_ci": rate_ci(solved, len(final)),
        "km": km,
    }


def fmt(x: float | None, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:,.{digits}f}"


def steps_text(x: float | None, budget: int) -> str:
    return f">{budget:,.0f}" if x is None else f"{x:,.0f}"


def describe(cell: dict | None, budget: int) -> list[str]:
    if cell is None:
        return ["not run"] + [""] * 4
    lo, hi = cell["mean_ci"]
    mlo, mhi = cell["median_ci"]
    slo, shi = cell["solved_ci"]
    km = cell["km"]
    return [
        str(cell["n"]),
        f"{fmt(cell['mean'])} [{fmt(lo)}, {fmt(hi)}]",
        f"{fmt(cell['median'])} [{fmt(mlo)}, {fmt(mhi)}]",
        f"{cell['solved'] / cell['n']:.0%} [{slo:.0%}, {shi:.0%}]",
        f"{steps_text(km['median'], budget)} [{steps_text(km['ci95'][0], budget)}, "
        f"{steps_text(km['ci95'][1], budget)}]",
    ]


SB3_SEEDS = 3
"""SB3 seeds a cell needs before its target is judged (5 where a run takes under 10 minutes)."""


def verdict(evoac: dict | None, sb3: dict | None, published: dict, margin: float) -> str:
    if evoac is None or sb3 is None or sb3["n"] < SB3_SEEDS:
        return "pending (SB3 seeds still running)" if sb3 else "pending"
    misses = []
    if evoac["median"] < sb3["median"] - margin:
        misses.append(f"median {fmt(evoac['median'])} < SB3's {fmt(sb3['median'])} - {margin:.1f}")
    bar = published["mean"] - published["std"]
    if sb3["median"] >= bar and evoac["median"] < bar:
        misses.append(f"median below rl-zoo's mean - std {fmt(bar)}")
    return "met" if not misses else "missed: " + "; ".join(misses)


def table(runs: Path, out: Path, only: list[tuple[str, str, dict]]) -> str:
    randoms = {env: random_return(env) for env in dict.fromkeys(env for _, env, _ in only)}
    lines = [
        "# Baselines: evoac's rlzoo presets, SB3 with the same settings, rl-zoo's figures",
        "",
        "Generated by `python benchmarks/baselines.py table` from evoac's runs (`python "
        "benchmarks/baselines.py train --seeds 100`) and SB3's per-seed results in "
        "`benchmarks/baselines/sb3/` (`benchmarks/baselines_sb3.py --all`). The protocol, the "
        "same on both sides, is in `benchmarks/baselines.py`: rl-zoo's budget, no early stop, "
        "100 deterministic episodes at 20 marks, final return = the last evaluation.",
        "",
        "Cells: final return mean and median over seeds with 95% bootstrap CIs; solved = final "
        "evaluation at or above the solve score (Wilson 95% CI); steps to solved: Kaplan-Meier "
        "median [95% CI] of the first mark that reached it. Margin: 10% of the gap between a "
        "random policy's return and the solve score, fixed before the runs. rl-zoo: its "
        "`benchmark.md`, one trained agent, mean +- std over its evaluation episodes.",
        "",
        "| algo | env | budget | rl-zoo | margin | side | seeds | final mean | final median | "
        "solved (final) | steps to the first solving mark | target |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for algo, env, entry in only:
        budget, score = int(entry["n_timesteps"]), SOLVE_SCORES[env]
        margin = 0.1 * abs(score - randoms[env])
        published = entry.get("published", {"mean": math.nan, "std": math.nan})
        ours = stats_cell(evoac_results(runs / f"{algo}__{env}", budget), budget, score)
        theirs = stats_cell(sb3_results(algo, env, score), budget, score)
        target = verdict(ours, theirs, published, margin)
        zoo = f"{fmt(published['mean'])} +- {fmt(published['std'])}"
        for side, cell in (("evoac", ours), ("SB3", theirs)):
            lines.append(
                f"| {algo} | {env} | {budget:,} | {zoo} | {margin:.1f} | {side} | "
                + " | ".join(describe(cell, budget))
                + f" | {target if side == 'evoac' else ''} |"
            )
    randoms_text = ", ".join(f"{env} {value:.1f}" for env, value in randoms.items())
    lines += ["", f"Random policy's mean return (100 episodes, Gymnasium, seed 0): {randoms_text}."]
    sb3_runs = [sb3_results(algo, env, 0.0) for algo, env, _ in only]
    versions = next((r["versions"] for r in sb3_runs if r), None)
    if versions:
        shown = ", ".join(f"{k} {v}" for k, v in versions.items())
        lines.append(f"SB3 side: {shown}; CPU, one torch thread.")
    text = "\n".join(lines) + "\n"
    out.write_text(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=("train", "table"))
    parser.add_argument("--algos", help="comma-separated: ppo,a2c,ars (default all)")
    parser.add_argument("--envs", help="comma-separated env ids (default all of rlzoo.toml)")
    parser.add_argument("--seeds", type=int, default=100, help="train: seeds 0..N-1")
    parser.add_argument("--runs", type=Path, default=Path("runs/baselines"))
    parser.add_argument("--out", type=Path, default=HERE / "baselines.md")
    opts = parser.parse_args()
    if opts.seeds < 1:
        fail(f"--seeds={opts.seeds} is out of range; expected >= 1")
    every = cells()
    algos = pick(opts.algos, list(dict.fromkeys(a for a, _, _ in every)), "--algos")
    envs = pick(opts.envs, list(dict.fromkeys(e for _, e, _ in every)), "--envs")
    chosen = [c for c in every if c[0] in algos and c[1] in envs]
    if opts.command == "train":
        import evoac

        evoac.configure_jax()
        for algo, env, entry in sorted(chosen, key=lambda c: c[2]["n_timesteps"]):
            budget = int(entry["n_timesteps"])
            train_cell(algo, env, budget, opts.seeds, opts.runs / f"{algo}__{env}")
    else:
        print(table(opts.runs, opts.out, chosen))


if __name__ == "__main__":
    main()
