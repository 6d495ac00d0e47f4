"""SB3 baselines: rl-baselines3-zoo's settings (benchmarks/rlzoo.toml), one seed a run.

    /work/sb3venv/bin/python benchmarks/baselines_sb3.py --algo ppo --env CartPole-v1 --seed 0 \
        --out benchmarks/baselines/sb3
    /work/sb3venv/bin/python benchmarks/baselines_sb3.py --all --out benchmarks/baselines/sb3
    /work/sb3venv/bin/python benchmarks/baselines_sb3.py --list --out benchmarks/baselines/sb3

A run builds the model as rl-zoo's exp_manager.py does (make_vec_env/DummyVecEnv seeded `seed`,
VecNormalize with rl-zoo's kwargs, `lin_X` schedules, ARS from sb3_contrib) on one CPU thread.
Protocol, the same for every algorithm: at the first callback at or after each of 20 marks
(k * n_timesteps / 20) and after training, 100 deterministic episodes, env i seeded
seed * 1000 + 10000 + i, each to its first episode end; observations normalised with the
training VecNormalize's frozen statistics, returns the raw env reward. Writes
OUT/{algo}__{env}__seed{seed}.json (skipped when present unless --force). `--all` runs every
cell, cheapest first, seed 0 of every cell before any other seed, then seeds up to 4 (a cell
whose seed 0 took under 10 minutes) or 2.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import tomllib
import traceback
from collections.abc import Callable
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np

TOML_PATH = Path(__file__).with_name("rlzoo.toml")
RLZOO_COMMIT = "22e3ff2450fd92033f7f032915e1f64894a09584"
N_MARKS = 20
N_EVAL_EPISODES = 100
FIVE_SEEDS_UNDER_S = 600.0
FIVE_SEEDS, THREE_SEEDS = 5, 3  # the issue: 5 seeds where one run takes under 10 minutes, else 3
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf", "delta_std")


class LinearToZero:
    """rl-zoo's SimpleLinearSchedule: `initial * progress_remaining` (from initial to 0)."""

    def __init__(self, initial_value: float) -> None:
        self.initial_value = float(initial_value)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.initial_value

    def __repr__(self) -> str:
        return f"LinearToZero({self.initial_value})"


def load_cells(path: Path = TOML_PATH) -> dict[tuple[str, str], dict[str, Any]]:
    """Every (algo, env) table of the toml, in file order, each the yml entry plus `published`."""
    data = tomllib.loads(path.read_text())
    return {
        (algo, env): dict(entry)
        for algo, envs in data.items()
        if isinstance(envs, dict)
        for env, entry in envs.items()
    }


def result_path(out: Path, algo: str, env: str, seed: int) -> Path:
    return out / f"{algo}__{env}__seed{seed}.json"


def preprocess(settings: dict[str, Any]) -> tuple[int, int, dict[str, Any] | None, dict[str, Any]]:
    """(n_envs, n_timesteps, VecNormalize kwargs or None, model kwargs), as exp_manager.py's
    _preprocess_hyperparams / _preprocess_schedules / _preprocess_normalization do."""
    from stable_baselines3.common.utils import ConstantSchedule

    hp = {k: v for k, v in settings.items() if k != "published"}
    n_envs = int(hp.pop("n_envs", 1))
    n_timesteps = int(hp.pop("n_timesteps"))
    for key in SCHEDULE_KEYS:
        if key not in hp:
            continue
        value = hp[key]
        if isinstance(value, str):
            _schedule, initial = value.split("_")
            hp[key] = LinearToZero(float(initial))
        elif value >= 0:  # negative: left as is (rl-zoo: "ex: for clipping")
            hp[key] = ConstantSchedule(float(value))
    normalize_kwargs: dict[str, Any] | None = None
    if "normalize" in hp:
        normalize = hp.pop("normalize")
        if isinstance(normalize, dict):
            normalize_kwargs = dict(normalize)
        elif normalize:
            normalize_kwargs = {}
        if normalize_kwargs is not None and "gamma" in hp:
            normalize_kwargs["gamma"] = hp["gamma"]
    if "policy_kwargs" in hp:
        hp["policy_kwargs"] = dict(hp["policy_kwargs"])
    return n_envs, n_timesteps, normalize_kwargs, hp


def algo_class(algo: str) -> type:
    from sb3_contrib import ARS
    from stable_baselines3 import A2C, PPO

    return {"a2c": A2C, "ppo": PPO, "ars": ARS}[algo]


class Evaluator:
    """100 envs seeded seed * 1000 + 10000 + i; each run to its first episode end, in a batch."""

    def __init__(self, env_id: str, seed: int) -> None:
        import gymnasium as gym

        self.envs = [gym.make(env_id) for _ in range(N_EVAL_EPISODES)]
        self.seeds = [seed * 1000 + 10000 + i for i in range(N_EVAL_EPISODES)]

    def returns(self, model: Any) -> np.ndarray:
        vecnorm = model.get_vec_normalize_env()
        obs = np.stack([env.reset(seed=s)[0] for env, s in zip(self.envs, self.seeds, strict=True)])
        totals = np.zeros(len(self.envs))
        active = np.ones(len(self.envs), dtype=bool)
        while active.any():
            idx = np.flatnonzero(active)
            batch = obs[idx]
            if vecnorm is not None:
                batch = vecnorm.normalize_obs(batch)  # frozen: normalize_obs never updates stats
            actions, _ = model.predict(batch, deterministic=True)
            for j, action in zip(idx, actions, strict=True):
                ob, reward, terminated, truncated, _ = self.envs[j].step(action)
                obs[j] = ob
                totals[j] += float(reward)
                if terminated or truncated:
                    active[j] = False
        return totals

    def close(self) -> None:
        for env in self.envs:
            env.close()


def make_mark_callback(marks: list[int], evaluate: Callable[[int], object]) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class MarkCallback(BaseCallback):
        """At the first step at or past each pending mark, evaluate once (at the actual count)."""

        def __init__(self) -> None:
            super().__init__()
            self.pending = list(marks)

        def _on_step(self) -> bool:
            if self.pending and self.num_timesteps >= self.pending[0]:
                crossed = [m for m in self.pending if self.num_timesteps >= m]
                self.pending = self.pending[len(crossed) :]
                for _ in crossed:
                    evaluate(self.num_timesteps)
            return True

    return MarkCallback()


def versions() -> dict[str, str]:
    import torch

    return {
        "sb3": version("stable_baselines3"),
        "sb3_contrib": version("sb3_contrib"),
        "torch": torch.__version__,
        "gymnasium": version("gymnasium"),
        "python": platform.python_version(),
    }


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def train_one(
    algo: str, env_id: str, seed: int, settings: dict[str, Any], timesteps: int | None = None
) -> dict[str, Any]:
    """Train one seed as rl-zoo would and evaluate it at the 20 marks; the result's dict."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    wall_start = time.perf_counter()
    torch.set_num_threads(1)
    set_random_seed(seed)  # rl_zoo3/train.py
    n_envs, budget, normalize_kwargs, hp = preprocess(settings)
    budget = timesteps or budget
    if algo == "ars" and n_envs > 1:
        raise ValueError("ARS with n_envs > 1 (rl-zoo's AsyncEval) is not supported here")
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=DummyVecEnv)
    if normalize_kwargs is not None:
        env = VecNormalize(env, **normalize_kwargs)
    model = algo_class(algo)(env=env, seed=seed, verbose=0, device="cpu", **hp)
    model.set_logger(Logger(folder=None, output_formats=[]))

    evaluator = Evaluator(env_id, seed)
    marks: list[dict[str, Any]] = []
    eval_seconds = 0.0
    tag = f"[{algo} {env_id} seed {seed}]"

    def evaluate(steps: int) -> np.ndarray:
        nonlocal eval_seconds
        start = time.perf_counter()
        returns = evaluator.returns(model)
        eval_seconds += time.perf_counter() - start
        mark = budget * (len(marks) + 1) // N_MARKS
        marks.append({"mark": mark, "steps": int(steps), "mean_return": float(returns.mean())})
        elapsed = time.perf_counter() - wall_start
        print(f"{tag} {steps:>9,} steps: mean return {returns.mean():9.2f}  ({elapsed:.0f}s)")
        sys.stdout.flush()
        return returns

    # marks 1..19 during training; the 20th after learn() returns, on the final model
    pending = [budget * k // N_MARKS for k in range(1, N_MARKS)]
    callback = make_mark_callback(pending, evaluate)
    learn_start = time.perf_counter()
    model.learn(total_timesteps=budget, callback=callback)
    learn_seconds = time.perf_counter() - learn_start
    train_seconds = learn_seconds - eval_seconds
    final = evaluate(model.num_timesteps)
    evaluator.close()
    env.close()
    return {
        "algo": algo,
        "env": env_id,
        "seed": seed,
        "timesteps": budget,
        "settings": {k: v for k, v in settings.items() if k != "published"},
        "published": settings.get("published"),
        "vecnormalize": normalize_kwargs,
        "marks": marks,
        "final_steps": int(model.num_timesteps),
        "final_returns": [float(r) for r in final],
        "final_mean": float(final.mean()),
        "final_std": float(final.std()),
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
        "wall_seconds": time.perf_counter() - wall_start,
        "steps_per_second": model.num_timesteps / train_seconds,
        "versions": versions(),
        "rlzoo_commit": RLZOO_COMMIT,
    }


def run_one(
    algo: str,
    env_id: str,
    seed: int,
    out: Path,
    cells: dict[tuple[str, str], dict[str, Any]],
    force: bool = False,
    timesteps: int | None = None,
) -> Path | None:
    """Train and write one run's JSON; None when it exists and not `force`."""
    path = result_path(out, algo, env_id, seed)
    if path.exists() and not force:
        print(f"skip {path} (exists)")
        return None
    result = train_one(algo, env_id, seed, cells[(algo, env_id)], timesteps)
    write_json(path, result)
    print(
        f"wrote {path}: final mean {result['final_mean']:.2f}, "
        f"{result['wall_seconds']:.0f}s ({result['steps_per_second']:.0f} steps/s training)"
    )
    sys.stdout.flush()
    return path


def ordered_cells(cells: dict[tuple[str, str], dict[str, Any]]) -> list[tuple[str, str]]:
    """Cheapest first: by n_timesteps, then toml order."""
    order = list(cells)
    return sorted(order, key=lambda c: (int(cells[c]["n_timesteps"]), order.index(c)))


def seeds_for(out: Path, algo: str, env_id: str) -> int | None:
    """5 when seed 0's run took under 10 minutes, else 3; None while seed 0 is not done."""
    path = result_path(out, algo, env_id, 0)
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    seconds = data.get("wall_seconds", data["train_seconds"])
    return FIVE_SEEDS if seconds < FIVE_SEEDS_UNDER_S else THREE_SEEDS


def run_all(out: Path, cells: dict[tuple[str, str], dict[str, Any]]) -> int:
    """Seed by seed over every cell (cheapest first), so that each cell reaches the seeds a
    verdict needs before any cell gets its fourth; failures logged and skipped. The number of
    failed runs."""
    failures = 0

    def attempt(algo: str, env_id: str, seed: int) -> None:
        nonlocal failures
        try:
            run_one(algo, env_id, seed, out, cells)
        except Exception:  # one bad run must not stop the rest
            failures += 1
            print(f"FAILED {algo} {env_id} seed {seed}:\n{traceback.format_exc()}")
            sys.stdout.flush()

    order = ordered_cells(cells)
    for algo, env_id in order:
        attempt(algo, env_id, 0)
    for seed in range(1, max(FIVE_SEEDS, THREE_SEEDS)):
        for algo, env_id in order:
            if seed < (seeds_for(out, algo, env_id) or 0):
                attempt(algo, env_id, seed)
    print(f"all done, {failures} failed")
    return failures


def list_cells(out: Path, cells: dict[tuple[str, str], dict[str, Any]]) -> None:
    for algo, env_id in ordered_cells(cells):
        done = [s for s in range(FIVE_SEEDS) if result_path(out, algo, env_id, s).exists()]
        n_seeds = seeds_for(out, algo, env_id)
        want = "?" if n_seeds is None else str(n_seeds)
        steps = int(cells[(algo, env_id)]["n_timesteps"])
        print(f"{algo:4} {env_id:26} {steps:>9,} steps  seeds done {done} of {want}")


def fail(message: str) -> None:
    print(message, file=sys.stderr)
    raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo")
    parser.add_argument("--env")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/baselines/sb3"))
    parser.add_argument("--force", action="store_true", help="rerun a run whose JSON exists")
    parser.add_argument("--all", action="store_true", help="every cell over its seeds")
    parser.add_argument("--list", action="store_true", help="the cells and their done seeds")
    parser.add_argument("--timesteps", type=int, help="override the budget (smoke tests only)")
    args = parser.parse_args(argv)
    cells = load_cells()
    if args.list:
        list_cells(args.out, cells)
        return 0
    if args.all:
        if args.timesteps:
            fail("--timesteps: not allowed with --all")
        return 1 if run_all(args.out, cells) else 0
    algos = sorted({a for a, _ in cells})
    if args.algo not in algos:
        fail(f"--algo: {args.algo!r} is not one of {', '.join(algos)}")
    envs = [e for a, e in cells if a == args.algo]
    if args.env not in envs:
        fail(f"--env: {args.env!r} is not one of {', '.join(envs)} (for {args.algo})")
    if args.seed is None or args.seed < 0:
        fail("--seed: a non-negative integer is required")
    if args.timesteps is not None and args.timesteps < N_MARKS:
        fail(f"--timesteps: at least {N_MARKS}")
    run_one(args.algo, args.env, args.seed, args.out, cells, args.force, args.timesteps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
