"""Training throughput of this working tree against another git revision, measured in one run.

    python benchmarks/compare_revisions.py --base HEAD~3                  # every paper algorithm
    python benchmarks/compare_revisions.py --base main --algos a2c,ea2c --seeds 100 --rounds 3

For a refactor that must not cost speed: the base revision is checked out in a temporary git
worktree, and each round runs every algorithm once in each tree (alternating which goes
first, so that drift on a shared machine falls on both), each in a fresh process through that
tree's own `benchmarks/throughput.py --worker train` (the paper preset, the default budget,
`early_stop` off, one evaluation at the end). Each tree has its own compilation cache, empty
at the start: the first round's compile is cold, later ones warm. Prints per algorithm the
fastest steady time (wall minus compile) of each tree, their ratio, and the cold compile times.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAPER_ALGORITHMS = ("a2c", "es", "es-best", "vanilla-ea2c", "ea2c")
DEFAULT_BUDGETS = {"a2c": 1000, "es": 5000, "es-best": 5000, "vanilla-ea2c": 10000, "ea2c": 5000}


def run_train(tree: Path, cache: str, algo: str, seeds: int) -> dict:
    """One `throughput.py --worker train` run of `tree`'s code in a fresh process."""
    args = json.dumps([algo, seeds, DEFAULT_BUDGETS[algo], "train-only", 1])
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), EVOAC_COMPILATION_CACHE=cache)
    script = tree / "benchmarks" / "throughput.py"
    cmd = [sys.executable, str(script), "--worker", "train", args]
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{tree.name}: {algo} failed: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="git revision to compare against")
    parser.add_argument("--algos", default=",".join(PAPER_ALGORITHMS), help="comma-separated")
    parser.add_argument("--seeds", type=int, default=100, help="seeds per run [100]")
    parser.add_argument("--rounds", type=int, default=2, help="runs per tree and algorithm [2]")
    opts = parser.parse_args()
    algos = [a.strip() for a in opts.algos.split(",") if a.strip()]
    unknown = [a for a in algos if a not in DEFAULT_BUDGETS]
    if unknown:
        parser.error(
            f"--algos {unknown[0]!r} is not allowed; expected {', '.join(DEFAULT_BUDGETS)}"
        )
    if opts.seeds < 1 or opts.rounds < 1:
        parser.error("--seeds and --rounds must be at least 1")
    with tempfile.TemporaryDirectory(prefix="evoac-compare-") as tmp:
        base = Path(tmp) / "base"
        add = ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), opts.base]
        if subprocess.run(add, capture_output=True, text=True).returncode != 0:
            parser.error(f"--base {opts.base!r} is not a revision of this repository")
        try:
            trees = {"base": base, "this": ROOT}
            caches = {name: tempfile.mkdtemp(dir=tmp, prefix=f"cache-{name}-") for name in trees}
            results: dict[tuple[str, str], list[dict]] = {}
            for round_ in range(opts.rounds):
                for algo in algos:
                    order = list(trees) if round_ % 2 == 0 else list(trees)[::-1]
                    for name in order:
                        result = run_train(trees[name], caches[name], algo, opts.seeds)
                        results.setdefault((name, algo), []).append(result)
                        print(f"round {round_ + 1} {name:>4} {algo:<13} {result}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)])
    print(f"\n{opts.seeds} seeds, fastest of {opts.rounds} rounds; base = {opts.base}")
    print("| algo | steady s: base | this | this / base | cold compile s: base | this |")
    print("|---|---:|---:|---:|---:|---:|")
    for algo in algos:
        base_runs, this_runs = results["base", algo], results["this", algo]
        steady = [min(r["steady_s"] for r in runs) for runs in (base_runs, this_runs)]
        cold = [runs[0]["compile_s"] for runs in (base_runs, this_runs)]
        print(
            f"| {algo} | {steady[0]:.2f} | {steady[1]:.2f} | {steady[1] / steady[0]:.3f} | "
            f"{cold[0]:.2f} | {cold[1]:.2f} |"
        )


if __name__ == "__main__":
    main()
