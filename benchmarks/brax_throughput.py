"""Env steps/s of evoac's training on a Brax env against a raw vmapped Brax rollout, one run.

    python benchmarks/brax_throughput.py                       # ppo on brax/hopper, 5 seeds
    python benchmarks/brax_throughput.py --algos ppo,eppo --seeds 5 --steps 200000

Needs the brax extra. Everything is measured in this one process, one after the other:

- **ceiling**: Brax's own env (`brax.envs.get_environment`, the same backend) stepped with
  uniform random actions in [-1, 1]: a jitted `lax.scan` of `env.step` vmapped over the same
  envs the algorithm steps (seeds x `num_envs`), seeds split over the CPU devices as the
  runner splits them; no policy, no reset, no learning, every step counted. The fastest of 3.
- **training**: `evoac.runner.train` of ALGO's preset for the env, `--steps` per seed, early
  stop off, one 1-episode evaluation at the end. The first run starts from an empty
  compilation cache (its compile time is what a first `evoac train` pays); a second run in
  the same process reuses the compiled program, and its wall time is the steady figure.

Prints training steps/s, the ceiling's and their ratio (target: at least 50%).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from throughput import cpu_name, fmt, load_average, ratio, time_over_seeds  # noqa: E402

TARGET = 0.5


def ceiling(env_id: str, seeds: int, num_envs: int, steps: int) -> dict:
    """Raw Brax steps/s at `seeds x num_envs` envs (see the module docstring)."""
    import jax

    from evoac.envs import get_env_spec
    from evoac.runner import split_devices

    env, _ = get_env_spec(env_id).factory()
    raw = env._env  # Brax's env itself: what the adapter wraps
    action_size = raw.action_size

    def one_seed(key):
        reset_key, key = jax.random.split(key)
        state = jax.vmap(raw.reset)(jax.random.split(reset_key, num_envs))

        def step(state, step_key):
            actions = jax.random.uniform(step_key, (num_envs, action_size), minval=-1, maxval=1)
            state = jax.vmap(raw.step)(state, actions)
            return state, state.reward.sum()

        return jax.lax.scan(step, state, jax.random.split(key, steps))[1].sum()

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    timed = time_over_seeds(one_seed, keys, split_devices(seeds))
    return {"steps_per_s": seeds * num_envs * steps / timed["best_s"], **timed}


def training(
    algo: str, env_id: str, seeds: int, steps: int, overrides: dict, seed_group: int = 0
) -> dict:
    """Two runs of `algo` (its preset with `overrides`): the first compiles (cold cache), the
    second is the steady one."""
    from evoac.algorithms.registry import build_config
    from evoac.runner import RunConfig, train

    horizon_episodes = 10**9  # no evaluation before the end of the budget
    run = RunConfig(
        algo=algo,
        env_id=env_id,
        num_seeds=seeds,
        max_episodes=0,
        max_steps=steps,
        eval_every=horizon_episodes,
        eval_episodes=1,
        early_stop=False,
        seed_group=seed_group,
    )
    config = build_config(algo, overrides=overrides, env_id=env_id)
    first = train(run, config, progress=False)
    again = train(run, config, progress=False)
    steady_s = again["wall_time_s"] - again["compile_time_s"]
    return {
        "preset": first["preset"],
        "steps": again["train_steps_total"],
        "first_wall_s": first["wall_time_s"],
        "cold_compile_s": first["compile_time_s"],
        "steady_s": steady_s,
        "steps_per_s": again["train_steps_total"] / steady_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="brax/hopper")
    parser.add_argument("--algos", default="ppo", help="comma-separated; e.g. ppo,eppo")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100_000, help="training steps per seed")
    parser.add_argument("--ceiling-steps", type=int, default=500, help="scan length per env")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="as evoac train's"
    )
    parser.add_argument("--seed-group", type=int, default=0, help="as evoac train's")
    opts = parser.parse_args()
    overrides = dict(item.split("=", 1) for item in opts.set)

    # An empty cache: the first run's compile is what a first `evoac train` pays.
    os.environ["EVOAC_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="evoac-brax-bench-")
    import evoac

    evoac.configure_jax()  # as `evoac train` runs: a CPU device per core, evoac's XLA flags
    from evoac.algorithms.registry import ALGORITHMS, build_config

    print(f"{opts.env}, {opts.seeds} seeds; {cpu_name()}, load average {load_average()}")
    for algo in opts.algos.split(","):
        if algo not in ALGORITHMS:
            print(f"{algo}: not registered here, skipped")
            continue
        num_envs = getattr(build_config(algo, env_id=opts.env), "num_envs", 1)
        trained = training(algo, opts.env, opts.seeds, opts.steps, overrides, opts.seed_group)
        raw = ceiling(opts.env, opts.seeds, num_envs, opts.ceiling_steps)
        share = ratio(trained["steps_per_s"], raw["steps_per_s"])
        print(
            f"{algo} (preset {trained['preset']}, {opts.seeds} x {num_envs} envs): "
            f"{fmt(trained['steps_per_s'])} steps/s steady ({trained['steps']:,} steps in "
            f"{trained['steady_s']:.1f} s); raw Brax ceiling {fmt(raw['steps_per_s'])} steps/s "
            f"on {raw['devices']} device(s); ratio {share:.2f} "
            f"({'meets' if share >= TARGET else 'misses'} the {TARGET:.0%} target)"
        )
        print(
            f"  first run (empty compilation cache): {trained['first_wall_s']:.1f} s wall, "
            f"{trained['cold_compile_s']:.1f} s of it compiling; the ceiling's compile "
            f"{raw['compile_s']:.1f} s"
        )


if __name__ == "__main__":
    main()
