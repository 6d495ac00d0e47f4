"""evoac's a2c and ppo on a Gymnasium env stepped on the host, against Stable-Baselines3.

    python benchmarks/host_gymnasium.py --sb3-python /path/to/sb3-venv/bin/python   # ~6 min
    python benchmarks/host_gymnasium.py --num-envs 4,16 --modes sync --rounds 5
    python benchmarks/host_gymnasium.py --step-ms 2 --algos ppo      # a slow env: async helps

Every figure is measured in this one run, each run in a fresh Python process; evoac and SB3
take turns, `--rounds` times per configuration, and the report gives each one's median steps/s
and the median evoac/SB3 ratio of the rounds with its range (this machine is shared and
noisy: single runs move by 2x). Env steps are training steps (evoac's accounting; SB3's
`num_timesteps`), per second of training: evoac's `steps_per_s` leaves out compilation, SB3's
timer starts after its model is built.

- **evoac a2c**: `--env gymnasium/ID`, one seed, `--num-envs N` (A2C's `episodes_per_update`:
  N episodes side by side, one update per N episodes), a step budget, one one-episode
  evaluation at the end. SB3 **A2C** runs its defaults (an update every 5 steps of its N envs):
  the same number of Gymnasium envs, not the same algorithm.
- **evoac ppo**: the same path with `num_envs=N` and evoac's ppo defaults (CleanRL's: 128 steps
  per env, 4 epochs of 4 minibatches). SB3 **PPO** runs those settings too (`n_steps=128`,
  `n_epochs=4`, `batch_size=N*128/4`, CleanRL's coefficients), so both do the same updates.
- **modes**: `sync` is evoac's `--vector-mode sync` against SB3's `DummyVecEnv` (both step the
  envs in the training process, one after the other); `async` is `--vector-mode async` (worker
  processes, at most one per core) against SB3's `SubprocVecEnv` (one process per env).
- `--step-ms MS` adds MS milliseconds of sleep to every step of the env (a simulator that
  makes the learner wait), for both: the case worker processes are for.

SB3 runs in `--sb3-python` (an interpreter with torch and stable-baselines3; default this one).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
from gymnasium.envs.classic_control import CartPoleEnv

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import cpu_name, load_average  # noqa: E402

ALGOS = ("a2c", "ppo")
SLOW_ID = "evoac-bench/SlowCartPole-v1"


class SlowCartPole(CartPoleEnv):
    """CartPole that sleeps `step_ms` milliseconds a step (a slow simulator)."""

    def __init__(self, step_ms: float = 0.0, **kwargs):
        super().__init__(**kwargs)
        self.step_ms = step_ms

    def step(self, action):
        time.sleep(self.step_ms / 1000)
        return super().step(action)


def env_for(env_id: str, step_ms: float) -> str:
    """The Gymnasium id to train on: `env_id`, or the slow CartPole registered for `step_ms`."""
    if not step_ms:
        return env_id
    gymnasium.register(
        SLOW_ID,
        entry_point=SlowCartPole,
        max_episode_steps=500,
        reward_threshold=475.0,
        kwargs={"step_ms": step_ms},
    )
    return SLOW_ID


def worker_evoac(
    algo: str, env_id: str, num_envs: int, steps: int, mode: str, step_ms: float
) -> dict:
    import evoac

    evoac.configure_jax()
    from evoac.algorithms.registry import build_config
    from evoac.runner import RunConfig, train

    env_id = env_for(env_id, step_ms)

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
        vector_mode=mode,
        **budget,
    )
    summary = train(run, config, progress=False)
    return {
        "steps": summary["train_steps_total"],
        "steps_per_s": summary["steps_per_s"],
        "compile_s": summary["compile_time_s"],
    }


def worker_sb3(
    algo: str, env_id: str, num_envs: int, steps: int, mode: str, step_ms: float
) -> dict:
    import torch
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    torch.set_num_threads(1)  # SB3's small networks run fastest on one thread
    env_id = env_for(env_id, step_ms)
    vec_env_cls = SubprocVecEnv if mode == "async" else DummyVecEnv
    if step_ms:  # a callable: SubprocVecEnv's workers do not have this process's registry

        def env_id():
            return gymnasium.wrappers.TimeLimit(SlowCartPole(step_ms), 500)

    env = make_vec_env(env_id, n_envs=num_envs, seed=0, vec_env_cls=vec_env_cls)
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
    env.close()
    return {"steps": model.num_timesteps, "steps_per_s": model.num_timesteps / seconds}


def _in_process(python: str, kind: str, *args: object) -> dict:
    cmd = [python, __file__, "--worker", kind, *map(str, args)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"{kind} {args} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="CartPole-v1", help="Gymnasium id")
    parser.add_argument("--num-envs", default="4", help="comma-separated env counts")
    parser.add_argument("--steps", type=int, default=20_000, help="training steps per run")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--modes", default="sync,async", help="sync, async or both")
    parser.add_argument("--rounds", type=int, default=3, help="evoac/SB3 turns per row")
    parser.add_argument("--step-ms", type=float, default=0.0, help="sleep per env step (ms)")
    parser.add_argument("--sb3-python", default=sys.executable, help="interpreter with SB3")
    parser.add_argument("--worker", nargs=7, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        kind, algo, env_id, num_envs, steps, mode, step_ms = args.worker
        work = worker_evoac if kind == "evoac" else worker_sb3
        print(json.dumps(work(algo, env_id, int(num_envs), int(steps), mode, float(step_ms))))
        return
    env = args.env + (f" + {args.step_ms:g} ms sleep a step" if args.step_ms else "")
    print(f"{env}, {args.steps} training steps per run, {args.rounds} rounds; {cpu_name()}")
    print(f"load average {load_average()}; env steps per second of training, medians")
    print(
        f"{'algo':<5} {'mode':<5} {'envs':>4} {'evoac':>8} {'SB3':>8} {'evoac/SB3':>9} "
        f"{'range':>12}  (evoac compile)"
    )
    for algo in args.algos.split(","):
        for mode in args.modes.split(","):
            for num_envs in (int(n) for n in args.num_envs.split(",")):
                ours, theirs, ratios, compile_s = [], [], [], []
                for _ in range(args.rounds):
                    common = (algo, args.env, num_envs)
                    run = _in_process(
                        sys.executable, "evoac", *common, args.steps, mode, args.step_ms
                    )
                    ref = _in_process(
                        args.sb3_python, "sb3", *common, run["steps"], mode, args.step_ms
                    )
                    ours.append(run["steps_per_s"])
                    theirs.append(ref["steps_per_s"])
                    ratios.append(run["steps_per_s"] / ref["steps_per_s"])
                    compile_s.append(run["compile_s"])
                print(
                    f"{algo:<5} {mode:<5} {num_envs:>4} {statistics.median(ours):>8.0f} "
                    f"{statistics.median(theirs):>8.0f} {statistics.median(ratios):>8.2f}x "
                    f"{min(ratios):>5.2f}-{max(ratios):.2f}x  "
                    f"({statistics.median(compile_s):.1f} s)",
                    flush=True,
                )
    print(f"load average {load_average()}")


if __name__ == "__main__":
    main()
