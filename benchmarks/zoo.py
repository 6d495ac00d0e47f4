"""benchmarks/zoo.md from the zoo's sweep (seeds 0-99) and the tuning sweeps (seeds 1000+).

    evoac sweep scripts/sweeps/zoo-tune.toml --out runs/zoo-tune --workers 2
    evoac sweep scripts/sweeps/zoo.toml --out runs/zoo --workers 2
    evoac sweep scripts/sweeps/zoo-equal.toml --out runs/zoo-equal --workers 2
    python benchmarks/zoo.py --equal runs/zoo-equal --out benchmarks/zoo-equal.md

Reads only the sweeps' sweep.csv files (`evoac sweep` writes them). A cell is one algorithm on
one env under the preset the zoo gives it; it "can" solve the env when its tuned preset solves
at least `TARGET` of the seeds; below that, the table names the best rate any tuning trial of
that algorithm and env reached on the held-out seeds. `--equal DIR` (alone) writes the zoo at
one env-step budget per env instead (`scripts/sweeps/zoo-equal.toml`), where an env with a
cell below `TARGET` is one that the equal-effort tuning covers.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

TARGET = 0.8
ENVS = (
    "CartPole-v0",
    "CartPole-v1",
    "Acrobot-v1",
    "MountainCar-v0",
    "Pendulum-v1",
    "MountainCarContinuous-v0",
    "brax/inverted_pendulum",
)
ALGOS = ("a2c", "ppo", "es", "es-best", "vanilla-ea2c", "ea2c", "vanilla-eppo", "eppo")


def read_rows(sweep_dir: Path) -> list[dict]:
    with (sweep_dir / "sweep.csv").open() as f:
        return list(csv.DictReader(f))


def number(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def pct(row: dict, key: str = "solved_rate") -> str:
    lo, hi = number(row[f"{key}_ci95_lo"]), number(row[f"{key}_ci95_hi"])
    return f"{number(row[key]):.0%} [{lo:.0%}, {hi:.0%}]"


def km(row: dict, unit: str) -> str:
    """KM median to solved in `unit` with its CI; `-` where fewer than half the seeds solved
    (the median is not reached), an open bound where the CI's is not."""
    median = number(row[f"solved_{unit}_km_median"])
    if math.isnan(median):
        return "-"
    lo, hi = (number(row[f"solved_{unit}_km_ci95_{end}"]) for end in ("lo", "hi"))
    show = lambda x: "?" if math.isnan(x) else f"{x:,.0f}"  # noqa: E731
    return f"{median:,.0f} [{show(lo)}, {show(hi)}]"


def budget(row: dict) -> str:
    """The trial's default budget: its algorithm's steps (E-PPO's), else its episodes (ppo's
    count an iteration as max(1, rollout steps // horizon) episodes, the runner's rule)."""
    from evoac.algorithms.registry import default_budget

    episodes, steps = default_budget(row["algo"], row["preset"], row["env"])
    if not episodes:
        return f"{steps:,} steps"
    return f"{number(row['budget_episodes']):,.0f} episodes"


def best_rows(rows: list[dict]) -> dict[tuple[str, str], dict]:
    """Per (algorithm, env), the row of the highest solved rate (the first of equals)."""
    best: dict[tuple[str, str], dict] = {}
    for row in rows:
        key = (row["algo"], row["env"])
        if key not in best or number(row["solved_rate"]) > number(best[key]["solved_rate"]):
            best[key] = row
    return best


def zoo_markdown(rows: list[dict], tuning: list[dict], commands: str) -> str:
    cells = best_rows(rows)  # a cell with several presets shows its best one
    tuned = best_rows(tuning)
    envs = [env for env in ENVS if any(env == e for _, e in cells)]
    algos = [a for a in ALGOS if any(a == x for x, _ in cells)]
    lines = [
        "# The zoo: each algorithm's preset on each environment",
        "",
        "Generated (every figure below comes from these commands):",
        "",
        *[f"    {line}" for line in commands.strip().splitlines()],
        "",
        "Presets were chosen on held-out seeds (1000 and up, `scripts/sweeps/zoo-tune.toml`); "
        "every figure here is on seeds 0-99 (vanilla-eppo and eppo: 0-19, a PPO population "
        "of 500k steps costing minutes a seed on a CPU; the `seeds` column), each cell one "
        "compiled multi-seed run under the algorithm's default budget on the env. "
        "A seed is solved when a greedy evaluation (100 episodes) "
        "averages the env's solve score (`evoac list`), and on MountainCar-v0 500 fresh "
        "episodes confirm it. Rates are Wilson 95% CIs; medians are Kaplan-Meier medians of "
        "training episodes (or env steps) to solved, seeds that never solve censored at their "
        "budget, with 95% CIs (`?`: the bound is not reached); `-`: fewer than half solved. "
        "ppo's episode budget counts an iteration as max(1, rollout steps // horizon) "
        "episodes. "
        f"A cell below {TARGET:.0%} is one where this algorithm cannot here: its note gives "
        "the best rate any tuning trial reached.",
        "",
        "`evoac train ALGO --env ID` with no `--preset` trains with the preset named here, "
        "but on the paper's envs (CartPole-v0, MountainCar-v0), where the paper's preset "
        "stays the default.",
        "",
        "Of the Brax envs only `brax/inverted_pendulum` has a solve score; its cells are the "
        "PPO-based algorithms under their `brax` presets on seeds 0-19 (vanilla-eppo 0-9), "
        "from `scripts/sweeps/zoo-brax.toml`, as a Brax program compiles for 1-3 minutes and "
        "steps at 3k-15k env steps/s on this CPU. The other algorithms (their `paper` presets "
        'there, untuned) and the other Brax envs (returns only: README, "Brax '
        'environments") are not in the zoo.',
        "",
        "## Solved rate",
        "",
        "| algorithm | " + " | ".join(envs) + " |",
        "|---|" + "---:|" * len(envs),
    ]
    for algo in algos:
        shown = []
        for env in envs:
            row = cells.get((algo, env))
            shown.append(
                f"{number(row['solved_rate']):.0%} ({row['preset']})" if row else "not run"
            )
        lines.append(f"| {algo} | " + " | ".join(shown) + " |")
    lines += [
        "",
        "## Every cell",
        "",
        "| env | algorithm | preset | seeds | budget | solved [95% CI] "
        "| median episodes to solved [95% CI] | median steps to solved [95% CI] | note |",
        "|---|---|---|---:|---|---:|---:|---:|---|",
    ]
    for env in envs:
        for row in sorted(
            (row for row in rows if row["env"] == env), key=lambda row: algos.index(row["algo"])
        ):
            algo = row["algo"]
            note = ""
            if number(row["solved_rate"]) < TARGET:
                found = tuned.get((algo, env))
                note = (
                    f"cannot here; best in tuning {number(found['solved_rate']):.0%} "
                    f"({found['preset']}, {found['num_seeds']} seeds)"
                    if found
                    else "cannot here; not tuned"
                )
            lines.append(
                f"| {env} | {algo} | {row['preset']} | {row['num_seeds']} | {budget(row)} "
                f"| {pct(row)} | {km(row, 'episodes')} | {km(row, 'steps')} | {note} |"
            )
    return "\n".join(lines) + "\n"


def equal_budget_markdown(rows: list[dict], command: str) -> str:
    """The zoo at one env-step budget per env: a solved-rate matrix (each cell its best
    preset) and every (algorithm, env, preset) row with its KM median steps to solved."""
    cells = best_rows(rows)
    envs = [env for env in ENVS if any(env == e for _, e in cells)]
    algos = [a for a in (*ALGOS, "ars") if any(a == x for x, _ in cells)]
    budgets = {row["env"]: number(row["budget_steps"]) for row in rows}
    below = sorted({env for (_, env), row in cells.items() if number(row["solved_rate"]) < TARGET})
    lines = [
        "# The zoo at one env-step budget",
        "",
        "Generated by",
        "",
        f"    {command}",
        "",
        "Every algorithm on an env gets the same budget in env steps: the largest `n_timesteps` "
        "among rl-zoo's ppo, a2c and ars entries for that env (CartPole-v0 takes CartPole-v1's; "
        "1M on MountainCar-v0), with the zoo's preset and, for ppo, a2c and ars, rl-zoo's "
        "(`rlzoo`). Seeds 0-99 (vanilla-eppo and eppo: 0-19), early stop on, about 100 "
        "greedy evaluations (100 episodes each) spaced over the budget; a seed is solved when "
        "one averages the env's solve score (on MountainCar-v0 500 fresh episodes confirm "
        "it). Rates are Wilson 95% "
        "CIs; medians are Kaplan-Meier medians of env steps to solved (censored at the "
        "budget) with 95% CIs. The matrix shows each cell's best preset.",
        "",
        "| algorithm | " + " | ".join(f"{env} ({budgets[env]:,.0f})" for env in envs) + " |",
        "|---|" + "---:|" * len(envs),
    ]
    for algo in algos:
        shown = []
        for env in envs:
            row = cells.get((algo, env))
            shown.append(f"{number(row['solved_rate']):.0%} ({row['preset']})" if row else "-")
        lines.append(f"| {algo} | " + " | ".join(shown) + " |")
    lines += [
        "",
        f"Envs with a cell below {TARGET:.0%} at this budget: "
        + (", ".join(below) if below else "none")
        + ". Only these get the equal-effort tuning (the same number of trials for every "
        "algorithm, drawn by TPE on held-out seeds).",
        "",
        "| env | algorithm | preset | seeds | solved [95% CI] | median steps to solved [95% CI] |",
        "|---|---|---|---:|---:|---:|",
    ]
    for env in envs:
        for row in sorted(
            (row for row in rows if row["env"] == env),
            key=lambda row: (algos.index(row["algo"]), row["preset"]),
        ):
            lines.append(
                f"| {env} | {row['algo']} | {row['preset']} | {row['num_seeds']} | {pct(row)} "
                f"| {km(row, 'steps')} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "zoo", type=Path, nargs="*", help="the zoo's sweep directories (a cell's best row is shown)"
    )
    parser.add_argument("--tuning", type=Path, action="append", default=[], help="repeatable")
    parser.add_argument("--equal", type=Path, help="the zoo at one step budget per env")
    parser.add_argument("--out", type=Path, help="write here (default: print)")
    opts = parser.parse_args()
    if bool(opts.equal) == bool(opts.zoo):
        print("zoo.py: give the zoo's sweep directories, or --equal DIR alone", file=sys.stderr)
        sys.exit(2)
    for sweep in [*opts.zoo, *opts.tuning, *([opts.equal] if opts.equal else [])]:
        if not (sweep / "sweep.csv").is_file():
            print(f"zoo.py: {sweep} holds no sweep.csv (evoac sweep writes one)", file=sys.stderr)
            sys.exit(2)
    tuning = [row for sweep in opts.tuning for row in read_rows(sweep)]
    commands = "\n".join(
        [
            *(
                f"evoac sweep scripts/sweeps/zoo-tune.toml --out {t} --workers 2"
                for t in opts.tuning[:1]
            ),
            *(f"evoac sweep scripts/sweeps/zoo.toml --out {z} --workers 2" for z in opts.zoo[:1]),
            *(
                f"evoac sweep scripts/sweeps/zoo-brax.toml --out {z} --workers 2"
                for z in opts.zoo[1:2]
            ),
            "python benchmarks/zoo.py "
            + " ".join([*map(str, opts.zoo), *(f"--tuning {t}" for t in opts.tuning)])
            + (f" --equal {opts.equal}" if opts.equal else "")
            + (f" --out {opts.out}" if opts.out else ""),
        ]
    )
    rows = [row for sweep in opts.zoo for row in read_rows(sweep)]
    if opts.equal:
        command = (
            f"evoac sweep scripts/sweeps/zoo-equal.toml --out {opts.equal} --workers 2\n    "
            f"python benchmarks/zoo.py --equal {opts.equal}"
            + (f" --out {opts.out}" if opts.out else "")
        )
        text = equal_budget_markdown(read_rows(opts.equal), command)
    else:
        text = zoo_markdown(rows, tuning, commands)
    if opts.out:
        opts.out.write_text(text)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
