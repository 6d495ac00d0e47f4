"""PPO on Pendulum-v1: evoac `ppo` against Stable-Baselines3, SBX and Rejax PPO, in one run.

    python benchmarks/ppo_pendulum.py --sb3-python PY --sbx-python PY --rejax-python PY
    python benchmarks/ppo_pendulum.py --quick ...                        # minutes, small budgets

Every configuration runs in a fresh process (whole-process time and peak RSS are honest), one
at a time, but for the references' return runs, `--jobs` at a time (their throughput is
measured alone, on a run of its own). The references need their own interpreters (torch;
SBX and Rejax pin their own JAX stacks): `--sb3-python`, `--sbx-python` (default: this one),
`--rejax-python` (default: none, Rejax not run; a venv with `rejax` and `gymnax==0.0.9`, the
last gymnax whose `step` returns the five values rejax 0.1.3 unpacks).

- **evoac**: `evoac.runner.train` of `ppo` with its Pendulum-v1 preset (`pendulum`) on gymnax
  Pendulum-v1, early stop off, one evaluation (100 greedy episodes: the mean action) at the
  end, at each of `--seeds`; up to 100 seeds a second run in the same process gives the
  steady time (wall minus compile), as `throughput.py` does.
- **ceiling**: the same PPO's rollouts (policy sampling, env step, auto-reset) at the same
  shapes (seeds x `num_envs` x `num_steps`), seeds split over the CPU devices as the runner
  splits them, with no update, no evaluation and no accounting: the fastest of 3 repeats.
- **SB3 PPO (rl-zoo)**: rl-zoo's Pendulum-v1 hyperparameters (4 envs x 1024 steps, 10 epochs of
  64-step minibatches, gamma 0.9, Adam 0.001, no entropy bonus, gSDE resampled every 4 steps),
  CPU, one torch thread, on Gymnasium Pendulum-v1. **SB3 PPO (evoac's settings)**: SB3 with
  the settings of evoac's preset (4 envs x 512 steps, 5 epochs x 4 minibatches, Adam 0.002,
  gamma 0.95, rewards normalised by `VecNormalize(norm_obs=False)`, 32x32 tanh, no gSDE): the
  "comparable settings" of the return-parity target. **SBX PPO**: `sbx.PPO` with rl-zoo's
  settings (gSDE where SBX has it), JAX on CPU.
- **Rejax PPO (evoac's settings)**: `rejax.PPO` with the `pendulum` preset's settings (4 envs x
  512 steps, 5 epochs x 4 minibatches, Adam 0.002 not annealed, gamma 0.95, rewards normalised,
  32x32 tanh), its evaluation callback off, `jit(vmap(train))` over the same seeds for the same
  steps on gymnax Pendulum-v1: steady time is the second call's, as evoac's.
- **throughput**: a reference's steps/s is its `learn` over `--ref-steps` steps in a process
  of its own; its whole-process time for our amount of work is its start-up plus our steps at
  that rate (one seed per process: its cost per step does not depend on the seed count).
- **returns**: each seed's final policy, 100 deterministic (mean-action) episodes, after the
  same number of env steps (`--steps`) for every system; median with a 95% bootstrap CI over
  seeds.

Writes `benchmarks/PPO_RESULTS.md` (or `--out`) and prints it.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from throughput import _rss_mb, cpu_name, fmt, load_average, ratio, time_over_seeds  # noqa: E402

ENV_ID = "Pendulum-v1"
EVAL_EPISODES = 100


# ---- workers: each runs in its own process and prints one JSON line --------------------------


def worker_evoac(seeds: int, steps: int, repeats: int) -> dict:
    import evoac

    evoac.configure_jax()  # as `evoac train` runs: a CPU device per core, evoac's XLA flags
    from evoac.runner import RunConfig, train

    episodes = steps // 200  # Pendulum's episodes last 200 steps: one evaluation, at the end
    run = RunConfig(
        algo="ppo",
        env_id=ENV_ID,
        num_seeds=seeds,
        max_episodes=0,
        max_steps=steps,
        eval_every=episodes,
        eval_episodes=EVAL_EPISODES,
        early_stop=False,
    )
    summary = train(run, progress=False)
    steady_s = summary["wall_time_s"] - summary["compile_time_s"]
    start = time.perf_counter()
    for _ in range(repeats - 1):
        again = train(run, progress=False)
        steady_s = min(steady_s, again["wall_time_s"] - again["compile_time_s"])
    return {
        "preset": summary["preset"],
        "steady_s": steady_s,
        "repeat_s": time.perf_counter() - start,
        "wall_s": summary["wall_time_s"],
        "compile_s": summary["compile_time_s"],
        "devices": summary["devices"],
        "train_steps": summary["train_steps_total"],
        "returns": [seed["final_eval_return"] for seed in summary["per_seed"]],
        "rss_mb": _rss_mb(),
    }


def worker_ceiling(seeds: int, steps: int) -> dict:
    import evoac

    evoac.configure_jax()
    import jax

    from evoac.algorithms.registry import build_config, get_entry
    from evoac.envs import make_env
    from evoac.runner import split_devices

    env, env_params, spec = make_env(ENV_ID)
    ppo = get_entry("ppo").build(build_config("ppo", env_id=ENV_ID), env, env_params, spec.horizon)
    iterations = max(1, steps // ppo.steps_per_iteration)

    def rollouts(key):  # one seed: `iterations` rollouts of its envs, no update
        init_key, key = jax.random.split(key)

        def one(state, rollout_key):
            state, batch = ppo.rollout(state, rollout_key)
            return state, batch.rewards.sum()

        keys = jax.random.split(key, iterations)
        return jax.lax.scan(one, ppo.init(init_key), keys)[1].sum()

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    timed = time_over_seeds(rollouts, keys, split_devices(seeds))
    total = seeds * iterations * ppo.steps_per_iteration
    return {"steps": total, "steps_per_s": total / timed["best_s"], **timed}


def _zoo_kwargs(sde: bool) -> dict:
    """rl-zoo's `ppo.yml` for Pendulum-v1 (n_envs 4 is the vector env's)."""
    kwargs = {"n_steps": 1024, "gae_lambda": 0.95, "gamma": 0.9, "n_epochs": 10,
              "ent_coef": 0.0, "learning_rate": 1e-3, "clip_range": 0.2}  # fmt: skip
    return kwargs | ({"use_sde": True, "sde_sample_freq": 4} if sde else {})


def _evoac_settings_kwargs() -> dict:
    """SB3's names for the settings of evoac's `pendulum` preset (batch 2048 in 4 minibatches)."""
    import torch

    return {
        "n_steps": 512, "batch_size": 512, "n_epochs": 5, "learning_rate": 2e-3, "gamma": 0.95,
        "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "policy_kwargs": {"net_arch": {"pi": [32, 32], "vf": [32, 32]},
                          "activation_fn": torch.nn.Tanh},
    }  # fmt: skip


def _final_return(model: Any, seed: int) -> float:
    """The mean of `EVAL_EPISODES` deterministic episodes on a fresh Gymnasium env."""
    import gymnasium

    env = gymnasium.make(ENV_ID)
    total = 0.0
    for episode in range(EVAL_EPISODES):
        obs, _ = env.reset(seed=10_000 * (seed + 1) + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
    return total / EVAL_EPISODES


def worker_reference(system: str, steps: int, seed: int, evaluate: bool) -> dict:
    """One seed of `system` (sb3-zoo, sb3-evoac, sbx-zoo): `learn` for `steps` steps."""
    start = time.perf_counter()
    import warnings

    warnings.filterwarnings("ignore")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecNormalize

    if system.startswith("sbx"):
        from sbx import PPO
    else:
        import torch
        from stable_baselines3 import PPO

        torch.set_num_threads(1)
    env = make_vec_env(ENV_ID, n_envs=4, seed=seed)
    note = ""
    if system == "sb3-evoac":
        env = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=0.95)
        kwargs = _evoac_settings_kwargs()
    else:
        kwargs = _zoo_kwargs(sde=True)
    try:
        model = PPO("MlpPolicy", env, device="cpu", seed=seed, verbose=0, **kwargs)
    except Exception as err:  # SBX without gSDE: rl-zoo's settings without it
        if not kwargs.get("use_sde"):
            raise
        note = f"no gSDE ({type(err).__name__}: {str(err)[:60]})"
        kwargs = _zoo_kwargs(sde=False)
        model = PPO("MlpPolicy", env, device="cpu", seed=seed, verbose=0, **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))  # no SB3-<time> folders
    setup_s = time.perf_counter() - start
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    learn_s = time.perf_counter() - start
    return {
        "steps": model.num_timesteps,
        "setup_s": setup_s,
        "learn_s": learn_s,
        "steps_per_s": model.num_timesteps / learn_s,
        "final_return": _final_return(model, seed) if evaluate else None,
        "note": note,
        "rss_mb": _rss_mb(),
    }


def worker_rejax(seeds: int, steps: int) -> dict:
    """Rejax's PPO with evoac's `pendulum` settings, `seeds` seeds vmapped: steady steps/s."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from rejax import PPO

    algo = PPO.create(
        env=ENV_ID, num_envs=4, num_steps=512, num_epochs=5, num_minibatches=4,
        learning_rate=2e-3, gamma=0.95, gae_lambda=0.95, clip_eps=0.2, ent_coef=0.0,
        vf_coef=0.5, max_grad_norm=0.5, normalize_rewards=True,
        reward_normalization_discount=0.95, total_timesteps=steps, eval_freq=steps,
        skip_initial_evaluation=True,
        agent_kwargs={"hidden_layer_sizes": (32, 32), "activation": "tanh"},
    )  # fmt: skip
    algo = algo.replace(eval_callback=lambda *_: ())
    train = jax.jit(jax.vmap(algo.train))
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    start = time.perf_counter()
    jax.block_until_ready(train(keys))
    first_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(train(keys))
    steady_s = time.perf_counter() - start
    done = seeds * (steps // 2048) * 2048
    return {"steps": done, "first_s": first_s, "steady_s": steady_s,
            "steps_per_s": done / steady_s, "repeat_s": steady_s, "rss_mb": _rss_mb()}  # fmt: skip


WORKERS = {
    "evoac": worker_evoac,
    "ceiling": worker_ceiling,
    "reference": worker_reference,
    "rejax": worker_rejax,
}


# ---- orchestration --------------------------------------------------------------------------


def run_worker(python: str, kind: str, *args: Any, cache: str | None = None) -> dict:
    """One worker in a fresh `python`; adds its whole-process wall time."""
    cmd = [python, str(Path(__file__).resolve()), "--worker", kind, json.dumps(args)]
    env = dict(os.environ)
    if cache is not None:
        env["EVOAC_COMPILATION_CACHE"] = cache
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    process_s = time.perf_counter() - start
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1][:200]}
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["process_s"] = process_s - result.get("repeat_s", 0.0)
    return result


def median_ci(values: list[float], rng_seed: int = 0) -> tuple[float, float, float]:
    """Median and a 95% percentile-bootstrap CI over seeds."""
    import numpy as np

    x = np.asarray(values, float)
    rng = np.random.default_rng(rng_seed)
    boots = np.median(rng.choice(x, (10_000, x.size)), axis=1)
    return float(np.median(x)), float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))


def pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f}%"


def reference_whole_s(ref: dict, steps: int) -> float | None:
    """A reference's whole-process time for `steps` steps: start-up plus steps at its rate."""
    if "error" in ref:
        return None
    return ref["process_s"] - ref["learn_s"] + steps / ref["steps_per_s"]


def returns_cell(values: list[float]) -> str:
    if not values:
        return "–"
    median, low, high = median_ci(values)
    share = sum(v >= -200 for v in values) / len(values)
    share_250 = sum(v >= -250 for v in values) / len(values)
    return f"{median:.0f} [{low:.0f}, {high:.0f}] | {share:.0%} | {share_250:.0%}"


def rejax_ratio(steady: float, row: dict) -> str:
    """evoac's steady steps/s over Rejax's at the same seeds and steps, this run."""
    r = row.get("rejax")
    if r is None or "error" in r:
        return "–"
    return f"{ratio(steady, r['steps_per_s']):.2f}x"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small budgets: a smoke run")
    parser.add_argument("--seeds", default="1,10,100,1000", help="evoac seed counts")
    parser.add_argument("--steps", type=int, default=200_000, help="env steps per seed")
    parser.add_argument("--steps-1000", type=int, default=20_000,
                        help="env steps per seed at 1000 seeds (throughput only)")  # fmt: skip
    parser.add_argument("--ref-steps", type=int, default=20_480, help="references' timed run")
    parser.add_argument("--return-seeds", type=int, default=10, help="SB3's return runs")
    parser.add_argument("--sbx-return-seeds", type=int, default=4,
                        help="SBX's return runs (slow on CPU: about 1k steps/s)")  # fmt: skip
    parser.add_argument("--jobs", type=int, default=2, help="references' return runs at once")
    parser.add_argument("--sb3-python", default=sys.executable)
    parser.add_argument("--sbx-python", default=sys.executable)
    parser.add_argument("--rejax-python", default=None, help="a venv with rejax (none: skip)")
    parser.add_argument("--out", type=Path, default=HERE / "PPO_RESULTS.md")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("args", nargs="?", default="[]", help=argparse.SUPPRESS)
    opts = parser.parse_args()
    if opts.worker:
        print(json.dumps(WORKERS[opts.worker](*json.loads(opts.args))))
        return
    if opts.quick:
        opts.seeds, opts.steps, opts.steps_1000 = "1,10", 8192, 4096
        opts.ref_steps, opts.return_seeds, opts.sbx_return_seeds = 4096, 2, 1
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    load_start = load_average()
    cache = tempfile.TemporaryDirectory(prefix="evoac-bench-cache-")  # cold compiles
    pythons = {"sb3-zoo": opts.sb3_python, "sb3-evoac": opts.sb3_python, "sbx-zoo": opts.sbx_python}

    def log(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    rows = []
    for seeds in [int(s) for s in opts.seeds.split(",")]:
        steps = opts.steps_1000 if seeds >= 1000 else opts.steps
        train = run_worker(sys.executable, "evoac", seeds, steps, 2 if seeds <= 100 else 1,
                           cache=cache.name)  # fmt: skip
        ceiling = run_worker(sys.executable, "ceiling", seeds, min(steps, 20_480))
        rejax = run_worker(opts.rejax_python, "rejax", seeds, steps) if opts.rejax_python else None
        rows.append(
            {"seeds": seeds, "steps": steps, "train": train, "ceiling": ceiling, "rejax": rejax}
        )
        log(f"evoac {seeds} seeds: {train if 'error' in train else round(train['process_s'], 1)}")
    timed = {}
    for system, python in pythons.items():
        timed[system] = run_worker(python, "reference", system, opts.ref_steps, 0, False)
        log(f"{system} timed: {timed[system]}")
    finals: dict[str, list] = {}
    with concurrent.futures.ThreadPoolExecutor(opts.jobs) as pool:
        futures = {
            (system, seed): pool.submit(
                run_worker, python, "reference", system, opts.steps, seed, True
            )
            for system, python in pythons.items()
            for seed in range(opts.sbx_return_seeds if system == "sbx-zoo" else opts.return_seeds)
        }
        for (system, seed), future in futures.items():
            result = future.result()
            finals.setdefault(system, []).append(result)
            log(f"{system} seed {seed}: {result.get('final_return', result.get('error'))}")
    load_end = load_average()
    report = render(opts, rows, timed, finals, started, load_start, load_end)
    opts.out.write_text(report)
    print(report)


def render(opts, rows, timed, finals, started, load_start, load_end) -> str:
    import jax

    cpu = cpu_name()
    base = {system: ref.get("steps_per_s") for system, ref in timed.items()}
    lines = [
        "# PPO on Pendulum-v1: evoac against Stable-Baselines3, SBX and Rejax",
        "",
        f"Generated by `python benchmarks/ppo_pendulum.py{' --quick' if opts.quick else ''}` on "
        f"{started}: {cpu}, {os.cpu_count()} cores, load average {load_start} at the start and "
        f"{load_end} at the end. JAX {jax.__version__} (evoac), Python "
        f"{platform.python_version()}. Every system trains on Pendulum-v1 (evoac: gymnax; the "
        "references: Gymnasium) for the same env steps per seed; how each figure is measured "
        "is in the script's docstring and `benchmarks/README.md`.",
        "",
        "## Throughput",
        "",
        "| system | seeds | env steps per seed | steady steps/s | whole-process steps/s | "
        "compile s | process s | peak RSS MB | ceiling steps/s | steady / ceiling | "
        "whole-process / SB3 (rl-zoo) | whole-process / SBX | steady / Rejax |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        t, c = row["train"], row["ceiling"]
        if "error" in t:
            lines.append(f"| evoac ppo | {row['seeds']} | {row['steps']:,} | error: {t['error']} |")
            continue
        steady = t["train_steps"] / t["steady_s"]
        whole = t["train_steps"] / t["process_s"]
        vs = {
            system: ratio(reference_whole_s(timed[system], t["train_steps"]), t["process_s"])
            for system in ("sb3-zoo", "sbx-zoo")
        }
        lines.append(
            f"| evoac ppo ({t['preset']}) | {row['seeds']} | {row['steps']:,} | {fmt(steady)} | "
            f"{fmt(whole)} | {t['compile_s']:.1f} | {t['process_s']:.1f} | {t['rss_mb']:.0f} | "
            f"{fmt(c.get('steps_per_s'))} | {pct(ratio(steady, c.get('steps_per_s')))}"
            f" | {fmt(vs['sb3-zoo'])}x | {fmt(vs['sbx-zoo'])}x | {rejax_ratio(steady, row)} |"
        )
    for row in rows:
        r = row.get("rejax")
        if r is None:
            continue
        if "error" in r:
            lines.append(f"| Rejax PPO | {row['seeds']} | {row['steps']:,} | error: {r['error']} |")
            continue
        lines.append(
            f"| Rejax PPO (evoac's settings) | {row['seeds']} | {row['steps']:,} | "
            f"{fmt(r['steps_per_s'])} | {fmt(r['steps'] / r['process_s'])} | – | "
            f"{r['process_s']:.1f} | {r['rss_mb']:.0f} | – | – | – | – | – |"
        )
    names = {"sb3-zoo": "SB3 PPO (rl-zoo settings, 1 torch thread)",
             "sb3-evoac": "SB3 PPO (evoac's settings, 1 torch thread)",
             "sbx-zoo": "SBX PPO (rl-zoo settings)"}  # fmt: skip
    for system, ref in timed.items():
        if "error" in ref:
            lines.append(f"| {names[system]} | 1 | {opts.ref_steps:,} | error: {ref['error']} |")
            continue
        note = f" ({ref['note']})" if ref.get("note") else ""
        lines.append(
            f"| {names[system]}{note} | 1 | {ref['steps']:,} | {fmt(base[system])} | "
            f"{fmt(ref['steps'] / ref['process_s'])} | – | {ref['process_s']:.1f} | "
            f"{ref['rss_mb']:.0f} | – | – | – | – |"
        )
    lines += [
        "",
        "## Final returns at equal env steps",
        "",
        f"Each seed's final policy: mean of {EVAL_EPISODES} deterministic (mean-action) "
        "episodes; median over seeds with a 95% bootstrap CI, and the share of seeds at or above "
        "-200 and -250.",
        "",
        "| system | seeds | env steps per seed | median final return [95% CI] | >= -200 "
        "| >= -250 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        t = row["train"]
        if "error" not in t and row["steps"] == opts.steps:
            cell = returns_cell(t["returns"])
            lines.append(f"| evoac ppo | {row['seeds']} | {row['steps']:,} | {cell} |")
    for system, results in finals.items():
        values = [r["final_return"] for r in results if "error" not in r]
        errors = [r["error"] for r in results if "error" in r]
        cell = returns_cell(values) + (f" ({len(errors)} failed: {errors[0]})" if errors else "")
        lines.append(f"| {names[system]} | {len(values)} | {opts.steps:,} | {cell} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
