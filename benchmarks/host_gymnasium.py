"""evoac's a2c and ppo on a Gymnasium env stepped on the host, against Stable-Baselines3.

    python benchmarks/host_gymnasium.py                   # CartPole-v1, 4 envs, about 2 minutes
    python benchmarks/host_gymnasium.py --num-envs 1,4,16 --steps 50000

Every figure is measured in this one run, each configuration in a fresh Python process. Env
steps are training steps (evoac's accounting; SB3's `num_timesteps`), per second of training:
evoac's `steps_per_s` leaves out compilation, SB3's timer starts after its model is built.

- **evoac a2c**: `--env gymnasium/ID`, one seed, `--num-envs N` (A2C's `episodes_per_update`:
  N episodes side by side, one update per N episodes), a step budget, one one-episode
  evaluation at the end. SB3 **A2C** runs its defaults (an update every 5 steps of its N envs):
  the same number of Gymnasium envs stepped in the same process, not the same algorithm.
- **evoac ppo**: the same path with `num_envs=N` and evoac's ppo defaults (CleanRL's: 128 steps
  per env, 4 epochs of 4 minibatches). SB3 **PPO** runs those settings too (`n_steps=128`,
  `n_epochs=4`, `batch_size=N*128/4`, CleanRL's coefficients), so both do the same updates.

SB3 steps its envs with `DummyVecEnv` (in-process, one after the other), as evoac's host path
does. Prints the absolute figures and evoac/SB3 ratios.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

ALGOS = ("a2c", "ppo")


def worker_evoac(algo: str, env_id: str, num_envs: int, steps: int) -> dict:
    import evoac

    evoac.configure_jax()
    from evoac.registry import build_config
    from evoac.runner import RunConfig, train

    field = {"a2c": "episodes_per_update", "ppo": "num_envs"}[algo]
    config = build_config(algo, "paper", {field: num_envs})
    # Budgets of whole iterations, evaluated once at the end: the runner steps a seed's
    # iterations past its budget up to the end of their block (masked, but on the host).
    if algo == "a2c":
        # As it learns, episodes grow from ~20 steps to the horizon: ~100 on average.
        episodes = max(num_envs, steps // 100 // num_envs * num_envs)
        budget = {"max_episodes": episodes, "eval_every": episodes}
    else:
        iterations = max(1, steps // (num_envs * config.num_steps))
        budget = {"max_episodes": 0, "max_steps": iterations * num_envs * config.num_steps}
        budget["eval_every"] = iterations * max(1, num_envs * config.num_steps // 500)
    run = RunConfig(
        algo=algo,
        env_id=f"gymnasium/{env_id}",
        num_seeds=1,
        eval_episodes=1,
        early_stop=False,
        **budget,
    )
    summary = train(run, config, progress=False)
    return {
        "steps": summary["train_steps_total"],
        "steps_per_s": summary["steps_per_s"],
        "compile_s": summary["compile_time_s"],
    }


def worker_sb3(algo: str, env_id: str, num_envs: int, steps: int) -> dict:
    import torch
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)  # SB3's small networks run fastest on one thread
    env = make_vec_env(env_id, n_envs=num_envs, seed=0)
    if algo == "a2c":
        model = A2C("MlpPolicy", env, device="cpu", seed=0)
    else:
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=128,
            batch_size=num_envs * 128 // 4,
            n_epochs=4,
            learning_rate=2.5e-4,
            gae_lambda=0.95,
            clip_range=0.2,
            ent_coef=0.01,
            vf_coef=0.5,
            max_grad_norm=0.5,
            device="cpu",
            seed=0,
        )
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - start
    return {"steps": model.num_timesteps, "steps_per_s": model.num_timesteps / seconds}


def _in_process(kind: str, algo: str, env_id: str, num_envs: int, steps: int) -> dict:
    args = [sys.executable, __file__, "--worker", kind, algo, env_id, str(num_envs), str(steps)]
    done = subprocess.run(args, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"{kind} {algo} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1", help="Gymnasium id")
    parser.add_argument("--num-envs", default="4", help="comma-separated env counts")
    parser.add_argument("--steps", type=int, default=40_000, help="training steps per run")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        kind, algo, env_id, num_envs, steps = args.worker
        work = worker_evoac if kind == "evoac" else worker_sb3
        print(json.dumps(work(algo, env_id, int(num_envs), int(steps))))
        return
    print(f"{args.env}, {args.steps} training steps per run; env steps per second of training")
    print(f"{'algo':<5} {'envs':>4} {'evoac':>9} {'SB3':>9} {'evoac/SB3':>9}  (evoac compile)")
    for algo in args.algos.split(","):
        for num_envs in (int(n) for n in args.num_envs.split(",")):
            ours = _in_process("evoac", algo, args.env, num_envs, args.steps)
            theirs = _in_process("sb3", algo, args.env, num_envs, ours["steps"])
            ratio = ours["steps_per_s"] / theirs["steps_per_s"]
            print(
                f"{algo:<5} {num_envs:>4} {ours['steps_per_s']:>9.0f} "
                f"{theirs['steps_per_s']:>9.0f} {ratio:>8.2f}x  ({ours['compile_s']:.1f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
