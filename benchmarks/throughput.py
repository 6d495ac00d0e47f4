"""Throughput of evoac against its rollout ceiling, Stable-Baselines3 A2C and a numpy loop.

    python benchmarks/throughput.py            # the full run (long: every algorithm, 1..1000 seeds)
    python benchmarks/throughput.py --quick    # a couple of minutes, smaller budgets
    python benchmarks/throughput.py --algos a2c,es --seeds 1,100 --reproduce

Everything is measured in one run on this machine, and every configuration runs in a fresh
Python process, so that peak memory (RSS) and whole-process time (interpreter start, imports,
compilation, training, writing results) are honest. Env steps are *training* env steps, the
runner's accounting: masked steps after an episode's end and evaluation episodes never count.

- **ceiling**: vmapped gymnax rollouts of the algorithm's actor network, no learning, at the
  algorithm's batch shape (seeds x episodes run side by side), every lane calling the policy and
  `env.step_env` for the whole horizon with no masking and no reset, every step counted: the
  raw cost of a policy-and-environment step at that batch width, with the seeds split over the
  CPU devices as the runner splits them (`evoac.runner.split_devices`). Each device runs its
  seeds both side by side and in the runner's groups (`evoac.runner.seed_group_size`), with
  the algorithm's lanes per seed and with one per candidate or learner of a generation (ES
  candidates take turns on a few lanes: fewer lanes must not lower the ceiling); the ceiling
  is the fastest. ES candidates act as in training (`ES.candidate_action`).
- **train-only**: `evoac.runner.train` of the algorithm's paper preset and default budget with
  `early_stop` off and a single one-episode evaluation at the end: the same kind of work as
  Stable-Baselines3's `learn`, which does not evaluate. Up to 100 seeds it runs twice in its
  process and the steady time (wall minus compile) is the faster run's, as the ceiling keeps
  its fastest repeat; whole-process time is the first run's.
- **default eval**: the same run with the runner's default evaluation (100 greedy episodes every
  50 training episodes), as `evoac train` and `evoac reproduce` run it.
- **SB3 A2C**: `A2C("MlpPolicy", "CartPole-v0", device="cpu")` with its defaults; its steps/s is
  measured on a fixed number of steps, and its whole-process time for our amount of work is
  its start-up plus our steps at its steady rate (its cost per step does not depend on the
  policy).
- **numpy A2C**: a single-seed numpy + Gymnasium loop of evoac's A2C (same networks, losses
  and Adam), for reference.

Writes benchmarks/RESULTS.md (or --out) and prints the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
QUICK_BUDGETS = {"a2c": 300, "es": 1000, "es-best": 1000, "vanilla-ea2c": 1020, "ea2c": 1000}
TARGETS_TEXT = """\
| target | measured | met |
|---|---|---|
"""


def time_over_seeds(per_seed, keys, devices: int, repeats: int = 3) -> dict:
    """`jax.vmap(per_seed)` over `keys` (one per seed), split over `devices` CPU devices as the
    runner splits seeds: its compile time and the fastest of `repeats` calls."""
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    fn = jax.vmap(per_seed)
    if devices > 1:
        mesh = Mesh(np.array(jax.devices()[:devices]), ("seeds",))
        fn = jax.shard_map(
            fn, mesh=mesh, in_specs=P("seeds"), out_specs=P("seeds"), check_vma=False
        )
        keys = jax.device_put(keys, NamedSharding(mesh, P("seeds")))
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(keys).compile()
    compile_s = time.perf_counter() - start
    best_s = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(keys))
        best_s = min(best_s, time.perf_counter() - start)
    return {"best_s": best_s, "compile_s": compile_s, "devices": devices}


# ---- workers: each runs in its own process and prints one JSON line --------------------------


def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker_train(algo: str, seeds: int, budget: int, eval_mode: str, repeats: int = 1) -> dict:
    """One run; `repeats - 1` more in the same process (the compiled program reused) give the
    steady time as the fastest run's, as the ceiling keeps its fastest repeat. `repeat_s` is
    their time, which is not part of the first run's whole process."""
    import evoac

    evoac.configure_jax()  # as `evoac train` runs: a CPU device per core, evoac's XLA flags
    from evoac.algorithms.registry import build_config
    from evoac.runner import RunConfig, train

    eval_every, eval_episodes = (50, 100) if eval_mode == "default" else (budget, 1)
    run = RunConfig(
        algo=algo,
        num_seeds=seeds,
        max_episodes=budget,
        early_stop=False,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
    )
    summary = train(run, build_config(algo, "paper"), progress=False)
    steady_s = summary["wall_time_s"] - summary["compile_time_s"]
    start = time.perf_counter()
    for _ in range(repeats - 1):
        again = train(run, build_config(algo, "paper"), progress=False)
        steady_s = min(steady_s, again["wall_time_s"] - again["compile_time_s"])
    return {
        "steady_s": steady_s,
        "repeat_s": time.perf_counter() - start,
        "wall_s": summary["wall_time_s"],
        "compile_s": summary["compile_time_s"],
        "devices": summary["devices"],
        "train_steps": summary["train_steps_total"],
        "train_episodes": int(sum(p["train_episodes"] for p in summary["per_seed"])),
        "eval_episodes": summary["eval_episodes_total"],
        "rss_mb": _rss_mb(),
    }


def ceiling_lane(env: Any, env_params: Any, choose: Callable, horizon: int) -> Callable:
    """`lane(params, key) -> return`: one lane of the ceiling.

    The lane steps for the whole horizon and every step counts: no masking, no reset (the
    physics runs on past a fall, at the same cost), no learning, no evaluation.
    `choose(params, obs, key)` is the algorithm's action function.
    """
    import jax
    import jax.numpy as jnp

    def lane(params: Any, key: Any) -> Any:
        reset_key, policy_key, env_key = jax.random.split(key, 3)
        obs, state = env.reset_env(reset_key, env_params)

        def body(carry, t):
            obs, state = carry
            action = choose(params, obs, jax.random.fold_in(policy_key, t))
            step_key = jax.random.fold_in(env_key, t)
            obs, state, reward, *_ = env.step_env(step_key, state, action, env_params)
            return (obs, state), reward

        return jax.lax.scan(body, (obs, state), jnp.arange(horizon))[1].sum()

    return lane


def worker_ceiling(algo: str, seeds: int, repeats: int) -> dict:
    import evoac

    evoac.configure_jax()  # the devices and flags of `evoac train`, before JAX starts
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    from evoac import distributions, networks
    from evoac.algorithms.registry import build_config, get_entry
    from evoac.envs import make_env
    from evoac.runner import seed_group_size, split_devices

    env, env_params, spec = make_env("CartPole-v0")
    config = build_config(algo, "paper")
    algorithm = get_entry(algo).build(config, env, env_params, spec.horizon)
    # ES candidates act through `ES.candidate_action` (greedy by default); A2C learners sample
    # their actions through `distributions.act`.
    es = getattr(algorithm, "es", algorithm)
    if hasattr(es, "candidate_action"):
        choose = es.candidate_action
    else:
        choose = lambda params, obs, key: distributions.act(actor, params, obs, key, greedy=False)  # noqa: E731
    actor, horizon = algorithm.actor, spec.horizon
    obs_dim = int(env.observation_space(env_params).shape[0])

    rollouts = jax.vmap(jax.vmap(ceiling_lane(env, env_params, choose, horizon)))
    devices = split_devices(seeds)
    best = {"steps_per_s": 0.0}
    compile_s = 0.0
    # Lanes per seed: the algorithm's, and one per candidate or learner of a generation (ES
    # candidates take turns on a few lanes: fewer lanes must not make a lower ceiling).
    per_seed = getattr(es, "lanes", algorithm.parallel_episodes)  # ES: its queue's lanes
    for lanes in sorted({per_seed, getattr(config, "population_size", 1)}):
        keys = jax.random.split(jax.random.PRNGKey(0), seeds * lanes).reshape(seeds, lanes, 2)
        params = jax.vmap(jax.vmap(lambda k: networks.init_params(actor, k, obs_dim)))(keys)
        group = seed_group_size(seeds // devices, lanes)

        def grouped(params, keys, group=group):  # a device's seeds in groups, as training
            local = keys.shape[0]
            split = lambda x: x.reshape(local // group, group, *x.shape[1:])  # noqa: E731
            out = jax.lax.map(lambda a: rollouts(*a), jax.tree.map(split, (params, keys)))
            return out.reshape(local, *out.shape[2:])

        # The faster of all a device's seeds side by side and the runner's groups of seeds,
        # each with the seeds split over the CPU devices exactly as the runner splits them.
        for shape in [rollouts, grouped] if group < seeds // devices else [rollouts]:
            fn, args = shape, (params, keys)
            if devices > 1:
                mesh = Mesh(np.array(jax.devices()[:devices]), ("seeds",))
                fn = jax.shard_map(
                    fn, mesh=mesh, in_specs=P("seeds"), out_specs=P("seeds"), check_vma=False
                )
                args = jax.device_put(args, NamedSharding(mesh, P("seeds")))
            start = time.perf_counter()
            compiled = jax.jit(fn).lower(*args).compile()
            compile_s = max(compile_s, time.perf_counter() - start)
            jax.block_until_ready(compiled(*args))
            best_s = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                jax.block_until_ready(compiled(*args))
                best_s = min(best_s, time.perf_counter() - start)
            steps = seeds * lanes * horizon
            if steps / best_s > best["steps_per_s"]:
                best = {"lanes": seeds * lanes, "steps": steps, "best_s": best_s}
                best["steps_per_s"] = steps / best_s
    return best | {"devices": devices, "compile_s": compile_s, "rss_mb": _rss_mb()}


def worker_sb3(steps: int, threads: int) -> dict:
    """SB3 A2C with its defaults; `threads` torch threads (0: torch's default)."""
    start = time.perf_counter()
    import warnings

    warnings.filterwarnings("ignore")
    import torch
    from stable_baselines3 import A2C
    from stable_baselines3.common.logger import Logger

    if threads:
        torch.set_num_threads(threads)
    model = A2C("MlpPolicy", "CartPole-v0", device="cpu", seed=0, verbose=0)
    # A logger with no outputs: `learn` would otherwise make an empty SB3-<time> folder in
    # the temporary directory on every run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    setup_s = time.perf_counter() - start
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    learn_s = time.perf_counter() - start
    return {
        "steps": steps,
        "threads": torch.get_num_threads(),
        "setup_s": setup_s,
        "learn_s": learn_s,
        "steps_per_s": steps / learn_s,
        "rss_mb": _rss_mb(),
    }


def worker_numpy(episodes: int) -> dict:
    """evoac's A2C (paper preset) for one seed: numpy networks, Gymnasium CartPole-v0."""
    import warnings

    import gymnasium
    import numpy as np

    warnings.filterwarnings("ignore")
    rng = np.random.default_rng(0)

    def dense(n_in, n_out):  # flax's default: lecun-normal kernel, zero bias
        return [rng.normal(0, np.sqrt(1.0 / n_in), (n_in, n_out)), np.zeros(n_out)]

    actor = dense(4, 32) + dense(32, 2)
    critic = dense(4, 10) + dense(10, 1)

    def forward(p, x):
        h = np.maximum(x @ p[0] + p[1], 0.0)
        return h, h @ p[2] + p[3]

    def backward(p, x, h, d_out):
        dh = (d_out @ p[2].T) * (h > 0)
        return [x.T @ dh, dh.sum(0), h.T @ d_out, d_out.sum(0)]

    class Adam:
        def __init__(self, params, lr):
            self.lr, self.t = lr, 0
            self.m = [np.zeros_like(q) for q in params]
            self.v = [np.zeros_like(q) for q in params]

        def step(self, params, grads):
            self.t += 1
            for i, g in enumerate(grads):
                self.m[i] = 0.9 * self.m[i] + 0.1 * g
                self.v[i] = 0.999 * self.v[i] + 0.001 * g * g
                m_hat = self.m[i] / (1 - 0.9**self.t)
                v_hat = self.v[i] / (1 - 0.999**self.t)
                params[i] -= self.lr * m_hat / (np.sqrt(v_hat) + 1e-8)

    actor_opt, critic_opt = Adam(actor, 0.01), Adam(critic, 0.01)
    env = gymnasium.make("CartPole-v0")
    start = time.perf_counter()
    steps = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        observations, actions, rewards = [], [], []
        done = False
        while not done:
            _, logits = forward(actor, obs[None].astype(np.float64))
            probs = np.exp(logits[0] - logits[0].max())
            action = int(rng.random() < probs[1] / probs.sum())
            observations.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(reward)
            done = terminated or truncated
        steps += len(rewards)
        x = np.asarray(observations, dtype=np.float64)
        returns = np.zeros(len(rewards))
        g = 0.0
        for t in reversed(range(len(rewards))):
            g = rewards[t] + 0.99 * g
            returns[t] = g
        n = len(rewards)
        hc, values = forward(critic, x)
        advantages = returns - values[:, 0]
        ha, logits = forward(actor, x)
        logits = logits - logits.max(1, keepdims=True)
        probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
        onehot = np.eye(2)[actions]
        d_logits = -(onehot - probs) * advantages[:, None] / n  # d/dlogits of -mean(A log pi)
        actor_opt.step(actor, backward(actor, x, ha, d_logits))
        d_values = (-2.0 * advantages / n)[:, None]  # d/dV of mean((G - V)^2)
        critic_opt.step(critic, backward(critic, x, hc, d_values))
    seconds = time.perf_counter() - start
    return {
        "episodes": episodes,
        "steps": steps,
        "seconds": seconds,
        "steps_per_s": steps / seconds,
        "rss_mb": _rss_mb(),
    }


WORKERS = {
    "train": worker_train,
    "ceiling": worker_ceiling,
    "sb3": worker_sb3,
    "numpy": worker_numpy,
}


# ---- orchestration --------------------------------------------------------------------------


CACHE_DIR: str | None = None
"""The compilation cache every worker of this run shares: empty at the start, so each
configuration's first compile is cold; `warm` reruns then show what the cache saves."""


def run_worker(kind: str, *args, timeout: float | None = 1800) -> dict:
    """Run one worker in a fresh interpreter; add its whole-process wall time and peak RSS."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, json.dumps(args)]
    env = dict(os.environ)
    if CACHE_DIR is not None:
        env["EVOAC_COMPILATION_CACHE"] = CACHE_DIR
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return {"error": f"timed out after {timeout:.0f} s"}
    process_s = time.perf_counter() - start
    if proc.returncode != 0:
        return {"error": (err.strip().splitlines() or ["failed"])[-1][:200]}
    result = json.loads(out.strip().splitlines()[-1])
    result["process_s"] = process_s - result.get("repeat_s", 0.0)
    return result


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def fmt(x: float | None, digits: int = 0) -> str:
    if x is None:
        return "–"
    if abs(x) >= 1e6:
        return f"{x / 1e6:.2f}M"
    if abs(x) >= 1e4:
        return f"{x / 1e3:.0f}k"
    return f"{x:,.{digits}f}"


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller budgets, seeds 1,10,100")
    parser.add_argument("--algos", default=None, help="comma-separated [every registered]")
    parser.add_argument("--seeds", default=None, help="comma-separated [1,10,100,1000]")
    parser.add_argument("--reproduce", action="store_true", help="also time `evoac reproduce`")
    parser.add_argument("--no-default-eval", action="store_true", help="skip the default-eval runs")
    parser.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("args", nargs="?", default="[]", help=argparse.SUPPRESS)
    opts = parser.parse_args()
    if opts.worker:
        print(json.dumps(WORKERS[opts.worker](*json.loads(opts.args))))
        return

    import tempfile

    from evoac.algorithms.registry import ALGORITHMS, default_budget

    global CACHE_DIR
    cache = tempfile.TemporaryDirectory(prefix="evoac-bench-cache-")
    CACHE_DIR = cache.name
    algos = opts.algos.split(",") if opts.algos else list(ALGORITHMS)
    seeds_list = [
        int(s) for s in (opts.seeds or ("1,10,100" if opts.quick else "1,10,100,1000")).split(",")
    ]
    budgets = {
        a: (QUICK_BUDGETS.get(a, 1000) if opts.quick else default_budget(a, "paper")[0])
        for a in algos
    }
    sb3_steps = 3000 if opts.quick else 20000
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    load_start = load_average()
    t_start = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:7.1f}s] {msg}", flush=True)

    log(f"load average {load_start}; algorithms {algos}; seeds {seeds_list}")
    # Torch's default threads and one thread (faster for small networks on a busy CPU): the
    # faster of the two is the baseline, so that no ratio is flattered by a slow setting.
    sb3_runs = [run_worker("sb3", sb3_steps, threads) for threads in (0, 1)]
    for run in sb3_runs:
        log(f"SB3 A2C: {run}")
    ok = [r for r in sb3_runs if "error" not in r]
    sb3 = max(ok, key=lambda r: r["steps_per_s"]) if ok else sb3_runs[0]
    sb3["all"] = sb3_runs
    numpy_ref = run_worker("numpy", 100 if opts.quick else 300)
    log(f"numpy A2C: {numpy_ref}")

    rows = []
    for algo in algos:
        for seeds in seeds_list:
            ceiling = run_worker("ceiling", algo, seeds, 5)
            # Steady from the faster of two runs, but one at 1000 seeds (minutes each).
            repeats = 2 if seeds <= 100 else 1
            train = run_worker("train", algo, seeds, budgets[algo], "train-only", repeats)
            row = {
                "algo": algo,
                "seeds": seeds,
                "budget": budgets[algo],
                "ceiling": ceiling,
                "train": train,
            }
            if seeds == 100 and not opts.no_default_eval:
                row["default"] = run_worker("train", algo, seeds, budgets[algo], "default")
            rows.append(row)
            log(f"{algo} x{seeds}: {summarise(row, sb3)}")

    warm = {}
    for algo in algos if not opts.quick else algos[:1]:
        if 100 in seeds_list:
            warm[algo] = run_worker("train", algo, 100, budgets[algo], "train-only")
            log(f"{algo} x100 again, warm compilation cache: {warm[algo]}")

    reproduce = None
    if opts.reproduce:
        reproduce = time_reproduce(log)
    load_end = load_average()
    text = render(
        rows, sb3, numpy_ref, reproduce, warm, opts, started, load_start, load_end, budgets
    )
    opts.out.write_text(text)
    print()
    print(text)
    log(f"wrote {opts.out}")


def steady(run: dict) -> float | None:
    if "error" in run:
        return None
    return run["train_steps"] / max(run.get("steady_s", run["wall_s"] - run["compile_s"]), 1e-9)


def whole(run: dict) -> float | None:
    if "error" in run:
        return None
    return run["train_steps"] / run["process_s"]


def sb3_whole_seconds(sb3: dict, steps: int) -> float | None:
    """SB3's whole-process time for `steps` env steps: its start-up plus steps at its rate."""
    if "error" in sb3:
        return None
    startup = sb3["process_s"] - sb3["learn_s"]
    return startup + steps / sb3["steps_per_s"]


def whole_vs_sb3(run: dict, sb3: dict) -> float | None:
    if "error" in run or "error" in sb3:
        return None
    return ratio(sb3_whole_seconds(sb3, run["train_steps"]), run["process_s"])


def summarise(row: dict, sb3: dict) -> str:
    t, c = row["train"], row["ceiling"]
    if "error" in t:
        return f"error: {t['error']}"
    return (
        f"{fmt(steady(t))} steps/s steady, {fmt(whole(t))} whole-process, "
        f"compile {t['compile_s']:.1f} s, process {t['process_s']:.1f} s, "
        f"RSS {t['rss_mb']:.0f} MB; ceiling {fmt(c.get('steps_per_s'))}; "
        f"x SB3 {fmt(ratio(steady(t), sb3.get('steps_per_s')))}"
    )


def time_reproduce(log) -> dict:
    """`evoac reproduce --seeds 100` twice: with an empty compilation cache, then warm."""
    import shutil
    import tempfile

    cache = tempfile.mkdtemp(prefix="evoac-bench-reproduce-cache-")
    env = dict(os.environ, EVOAC_COMPILATION_CACHE=cache)
    result = {}
    for label in ("cold", "warm"):
        out = Path(tempfile.mkdtemp(prefix="evoac-bench-reproduce-"))
        cmd = [sys.executable, "-m", "evoac.cli", "reproduce", "--seeds", "100", "--quiet"]
        start = time.perf_counter()
        proc = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, env=env)
        seconds = time.perf_counter() - start
        per_algo = {}
        for summary in sorted(out.glob("runs/*/summary.json")):
            s = json.loads(summary.read_text())
            per_algo[s["algo"]] = {
                "wall_s": s["wall_time_s"],
                "compile_s": s["compile_time_s"],
                "ahead_s": s.get("compiled_ahead_s", 0.0),
            }
        shutil.rmtree(out, ignore_errors=True)
        result[label] = {"seconds": seconds, "returncode": proc.returncode, "per_algo": per_algo}
        log(f"evoac reproduce --seeds 100, {label} cache: {seconds:.1f} s (rc {proc.returncode})")
    shutil.rmtree(cache, ignore_errors=True)
    return result


def render(
    rows, sb3, numpy_ref, reproduce, warm, opts, started, load_start, load_end, budgets
) -> str:
    import jax

    sb3_rate = sb3.get("steps_per_s")
    lines = [
        "# evoac throughput",
        "",
        f"Generated by `python benchmarks/throughput.py{' --quick' if opts.quick else ''}"
        f"{' --reproduce' if opts.reproduce else ''}` on {started}: {cpu_name()}, "
        f"{os.cpu_count()} cores, load average {load_start} at the start and {load_end} at the end "
        f"(other jobs share this machine, so compare the ratios, which are measured in one run). "
        f"JAX {jax.__version__}, Python {platform.python_version()}. CartPole-v0, paper presets, "
        f"`early_stop` off, budgets (episodes per seed) "
        f"{', '.join(f'{a} {b}' for a, b in budgets.items())}.",
        "",
        "Env steps are training env steps (masked steps and evaluation episodes never count). "
        "*Steady* excludes compilation (the runner's `wall_time_s - compile_time_s`), the "
        "faster of two runs in one process up to 100 seeds (one at 1000), as the ceiling keeps "
        "its fastest repeat; "
        "*whole-process* is from interpreter start to exit, in a fresh process. "
        "The ceiling runs the same actor network with no learning at the same batch shape, "
        "every lane stepping for the whole horizon with no masking, reset or learning, every "
        "step counted; each device runs its seeds both side by side and in the runner's groups "
        "of seeds, and the ceiling is the faster. *Devices*: the CPU devices (one per core) the "
        "seeds are split over, for training and ceiling alike.",
        "",
        "## References",
        "",
        "| system | env steps/s | notes |",
        "|---|---:|---|",
    ]
    if "error" not in sb3:
        for run in sb3["all"]:
            if "error" in run:
                continue
            chosen = " (the baseline below)" if run is sb3 else ""
            lines.append(
                f"| Stable-Baselines3 A2C (defaults, CPU, {run['threads']} torch thread"
                f"{'s' if run['threads'] != 1 else ''}){chosen} | {fmt(run['steps_per_s'])} | "
                f"{run['steps']} steps in {run['learn_s']:.1f} s; start-up "
                f"{run['process_s'] - run['learn_s']:.1f} s; RSS {run['rss_mb']:.0f} MB |"
            )
    else:
        lines.append(f"| Stable-Baselines3 A2C | – | {sb3['error']} |")
    if "error" not in numpy_ref:
        lines.append(
            f"| numpy + Gymnasium loop of evoac's A2C, 1 seed | {fmt(numpy_ref['steps_per_s'])} | "
            f"{numpy_ref['episodes']} episodes, {numpy_ref['steps']} steps in "
            f"{numpy_ref['seconds']:.1f} s |"
        )
    else:
        lines.append(f"| numpy A2C | – | {numpy_ref['error']} |")
    lines += [
        "",
        "## Training throughput (train-only: one final evaluation, like SB3's `learn`)",
        "",
        "| algo | seeds | devices | train env steps | steady steps/s | whole-process steps/s | "
        "compile s | process s | peak RSS MB | ceiling steps/s | steady / ceiling | "
        "steady / SB3 | whole-process / SB3 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        t, c = row["train"], row["ceiling"]
        if "error" in t:
            lines.append(f"| {row['algo']} | {row['seeds']} | error: {t['error']} |" + " |" * 10)
            continue
        lines.append(
            f"| {row['algo']} | {row['seeds']} | {t['devices']} | {t['train_steps']:,} | "
            f"{fmt(steady(t))} | "
            f"{fmt(whole(t))} | {t['compile_s']:.1f} | {t['process_s']:.1f} | {t['rss_mb']:.0f} | "
            f"{fmt(c.get('steps_per_s'))} | {fmt_pct(ratio(steady(t), c.get('steps_per_s')))} | "
            f"{fmt(ratio(steady(t), sb3_rate))}x | {fmt(whole_vs_sb3(t, sb3))}x |"
        )
    default_rows = [r for r in rows if "default" in r]
    if default_rows:
        lines += [
            "",
            "## With the default evaluation (100 greedy episodes every 50 training episodes)",
            "",
            "Evaluation episodes are not training steps, so they lower steps/s: this is what "
            "`evoac train` and `evoac reproduce` pay.",
            "",
            "| algo | seeds | train env steps | eval episodes | steady steps/s | process s | "
            "compile s | peak RSS MB | steady / SB3 | whole-process / SB3 | "
            "process s vs train-only |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for row in default_rows:
            d, t = row["default"], row["train"]
            if "error" in d:
                lines.append(f"| {row['algo']} | {row['seeds']} | error: {d['error']} |" + " |" * 8)
                continue
            lines.append(
                f"| {row['algo']} | {row['seeds']} | {d['train_steps']:,} | "
                f"{d['eval_episodes']:,} | {fmt(steady(d))} | {d['process_s']:.1f} | "
                f"{d['compile_s']:.1f} | {d['rss_mb']:.0f} | "
                f"{fmt(ratio(steady(d), sb3_rate))}x | {fmt(whole_vs_sb3(d, sb3))}x | "
                f"{fmt(ratio(d['process_s'], t.get('process_s')), 2)}x |"
            )
    growth = growth_rows(rows)
    if growth:
        lines += [
            "",
            "## Growth with seeds (train-only)",
            "",
            "| algo | seeds | process s | steady s | ratio of process s | ratio of steady s | "
            "ratio of train env steps |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        lines += growth
    if warm:
        lines += [
            "",
            "## Second run, warm compilation cache (train-only, 100 seeds)",
            "",
            "The runner keeps compiled programs on disk (`EVOAC_COMPILATION_CACHE`, default "
            "`~/.cache/evoac/jax`); a rerun of the same shapes skips XLA's compilation, leaving "
            "tracing and lowering.",
            "",
            "| algo | compile s (cold -> warm) | process s (cold -> warm) | "
            "whole-process steps/s | whole-process / SB3 |",
            "|---|---:|---:|---:|---:|",
        ]
        cold = {r["algo"]: r["train"] for r in rows if r["seeds"] == 100}
        for algo, w in warm.items():
            c = cold.get(algo, {})
            if "error" in w or "error" in c:
                continue
            lines.append(
                f"| {algo} | {c['compile_s']:.1f} -> {w['compile_s']:.1f} | "
                f"{c['process_s']:.1f} -> {w['process_s']:.1f} | {fmt(whole(w))} | "
                f"{fmt(whole_vs_sb3(w, sb3))}x |"
            )
    if reproduce is not None:
        lines += [
            "",
            "## `evoac reproduce --seeds 100` (five algorithms, CartPole-v0, paper presets)",
            "",
            "With the runner's default evaluation and `early_stop` off, as `reproduce` runs; "
            "first with an empty compilation cache, then again with the cache it filled. "
            "Each cell is the run's wall time (its compile time); every algorithm after the "
            "first compiles ahead, in a thread while the previous one trains, which is outside "
            "its wall time (`compiled_ahead_s` in its summary, shown as *ahead*).",
            "",
            "| cache | total s | "
            + " | ".join(f"{a} s (compile)" for a in reproduce["cold"]["per_algo"])
            + " |",
            "|---|---:|" + "---:|" * len(reproduce["cold"]["per_algo"]),
        ]
        for label, r in reproduce.items():
            cells = " | ".join(
                f"{v['wall_s']:.1f} ({v['compile_s']:.1f})"
                if not v.get("ahead_s")
                else f"{v['wall_s']:.1f} (ahead {v['ahead_s']:.1f})"
                for v in r["per_algo"].values()
            )
            rc = "" if r["returncode"] == 0 else f" (exit code {r['returncode']})"
            lines.append(f"| {label}{rc} | {r['seconds']:.1f} | {cells} |")
    lines += ["", "## Targets", "", *targets(rows, sb3, reproduce, warm)]
    return "\n".join(lines) + "\n"


def fmt_pct(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{100 * x:.1f}%" if x < 0.1 else f"{100 * x:.0f}%"


def growth_rows(rows: list[dict]) -> list[str]:
    out = []
    by_key = {(r["algo"], r["seeds"]): r["train"] for r in rows}
    for algo in dict.fromkeys(r["algo"] for r in rows):
        a, b = by_key.get((algo, 100)), by_key.get((algo, 1000))
        if not a or not b or "error" in a or "error" in b:
            continue
        sa, sb = a["wall_s"] - a["compile_s"], b["wall_s"] - b["compile_s"]
        out.append(
            f"| {algo} | 100 -> 1000 | {a['process_s']:.1f} -> {b['process_s']:.1f} | "
            f"{sa:.1f} -> {sb:.1f} | {b['process_s'] / a['process_s']:.2f}x | {sb / sa:.2f}x | "
            f"{b['train_steps'] / a['train_steps']:.2f}x |"
        )
    return out


def targets(rows: list[dict], sb3: dict, reproduce: dict | None, warm: dict) -> list[str]:
    out = [TARGETS_TEXT.rstrip("\n")]
    by_key = {(r["algo"], r["seeds"]): r for r in rows}

    def add(name: str, value: str, ok: bool | None) -> None:
        out.append(f"| {name} | {value} | {'–' if ok is None else ('yes' if ok else 'no')} |")

    a2c = by_key.get(("a2c", 100))
    if a2c and "error" not in a2c["train"]:
        r = ratio(steady(a2c["train"]), sb3.get("steps_per_s"))
        add("A2C x100 steady >= 1000x SB3 A2C", f"{fmt(r)}x", None if r is None else r >= 1000)
        r = whole_vs_sb3(a2c["train"], sb3)
        add("A2C x100 whole-process >= 500x SB3 A2C", f"{fmt(r)}x", None if r is None else r >= 500)
    for (algo, seeds), row in by_key.items():
        if seeds != 100 or "error" in row["train"]:
            continue
        r = ratio(steady(row["train"]), row["ceiling"].get("steps_per_s"))
        add(f"{algo} x100 >= 40% of the ceiling", fmt_pct(r), None if r is None else r >= 0.4)
    for (algo, seeds), row in by_key.items():
        if seeds != 100 or "error" in row["train"]:
            continue
        c = row["train"]["compile_s"]
        w = warm.get(algo, {}).get("compile_s")
        value = f"{c:.1f} s cold" + ("" if w is None else f", {w:.1f} s warm")
        add(f"{algo} compile < 5 s", value, c < 5)
    for (algo, seeds), row in by_key.items():
        if seeds != 100 or "error" in row["train"]:
            continue
        rss = row["train"]["rss_mb"]
        add(f"{algo} x100 peak RSS < 2 GB", f"{rss:.0f} MB", rss < 2048)
    for algo in dict.fromkeys(a for a, _ in by_key):
        a, b = by_key.get((algo, 100)), by_key.get((algo, 1000))
        if not a or not b or "error" in a["train"] or "error" in b["train"]:
            continue
        g = b["train"]["process_s"] / a["train"]["process_s"]
        add(f"{algo} 1000 seeds <= 12x the time of 100 seeds", f"{g:.2f}x", g <= 12)
    if reproduce is not None:
        cold, warm_s = reproduce["cold"]["seconds"], reproduce["warm"]["seconds"]
        add(
            "`evoac reproduce` (5 x 100 seeds) < 60 s",
            f"{cold:.1f} s cold cache, {warm_s:.1f} s warm",
            cold < 60,
        )
    return out


if __name__ == "__main__":
    main()
