"""Trained policies outside evoac: scoring in real Gymnasium (or gymnax), GIFs of episodes.

`evaluate_run` scores every seed's final policy in `gymnasium.make(ENV_ID)`, the environment
the ids of `evoac.envs` are named after (or in the gymnax env training used), and merges the
result, per backend, into `RUN_DIR/eval.json`. `render_episode` records one episode through
Gymnasium's `rgb_array` rendering (needs the `render` extra: pygame and pillow).
"""

from __future__ import annotations

import io
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

from evoac.envs import episode_returns, get_env_spec, make_env
from evoac.envs.host import close_host_envs
from evoac.errors import EvoacError
from evoac.policy import Policy, TrainedRun, load_policy, load_run
from evoac.runner import atomic_write

BACKENDS = ("gymnasium", "gymnax")
EVAL_FILE = "eval.json"
RENDER_EXTRA = "pip install 'evoac[render]' (in a clone: pip install -e '.[render]')"
"""How to install what rendering needs; the README says the same."""


def make_gymnasium_env(env_id: str, render_mode: str | None = None) -> Any:
    """The Gymnasium twin of `env_id` (`EnvSpec.gymnasium_id`), checked to have the horizon
    evoac trains with."""
    import gymnasium

    spec = get_env_spec(env_id)
    if spec.gymnasium_id is None:
        raise EvoacError(f"{env_id} has no Gymnasium twin; use --backend gymnax")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date" there; it is ours
        env = gymnasium.make(spec.gymnasium_id, render_mode=render_mode)
    limit = env.spec.max_episode_steps if env.spec is not None else None
    if limit != spec.horizon:
        env.close()
        raise EvoacError(
            f"Gymnasium's {env_id} stops after {limit} steps, evoac's after {spec.horizon}; "
            "their returns are not comparable"
        )
    return env


def episode_seeds(eval_seed: int, episodes: int, trained_seed: int = 0) -> list[int]:
    """Start-state seeds of one trained seed's evaluation episodes.

    Every trained seed gets its own draw (as in the gymnax backend), so the per-seed scores are
    independent estimates: with one shared set of start states, a set that happens to be hard
    moves every seed's score the same way, the standard error over seeds understates the
    uncertainty, and the per-seed solved flags rise and fall together.
    """
    sequence = np.random.SeedSequence([eval_seed, trained_seed])
    return [int(s) for s in sequence.generate_state(episodes)]


def gymnasium_returns(
    policy: Policy, env_id: str, episodes: int, eval_seed: int = 0, trained_seed: int = 0
) -> np.ndarray:
    """Undiscounted return of each of `episodes` Gymnasium episodes of `policy`."""
    env = make_gymnasium_env(env_id)
    returns = []
    try:
        for start in episode_seeds(eval_seed, episodes, trained_seed):
            obs, _ = env.reset(seed=start)
            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(policy(obs))
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return np.asarray(returns)


def gymnax_returns(
    trained: TrainedRun, episodes: int, eval_seed: int = 0, stochastic: bool = False
) -> np.ndarray:
    """`[seeds, episodes]` returns of every seed's final policy in the training env (gymnax)."""
    env, env_params, spec = make_env(trained.run.env_id, trained.run.vector_mode)
    actor, distribution = trained.algorithm.actor, trained.algorithm.distribution

    @jax.jit
    def one_seed(params: Any, key: jax.Array) -> jax.Array:
        def policy(obs, k):
            return distribution.act(actor, params, obs, k, greedy=not stochastic)

        return episode_returns(env, env_params, policy, key, spec.horizon, episodes)[0]

    base = jax.random.PRNGKey(eval_seed)
    try:
        rows = [
            np.asarray(one_seed(trained.params_of(seed), jax.random.fold_in(base, seed)))
            for seed in trained.seeds
        ]
    finally:
        close_host_envs(env)
    return np.stack(rows)


def _describe(returns: np.ndarray) -> dict:
    return {
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "min_return": float(returns.min()),
        "max_return": float(returns.max()),
    }


def evaluate_run(
    run_dir: str | Path,
    episodes: int = 100,
    backend: str = "gymnasium",
    stochastic: bool = False,
    eval_seed: int = 0,
    write: bool = True,
) -> dict:
    """Score every seed's final policy on `episodes` episodes of `backend`.

    Returns (and with `write`, merges into `RUN_DIR/eval.json` under the backend's name) the
    per-seed mean, spread and solved flag (mean >= the env's solve score), and their summary.
    """
    if backend not in BACKENDS:
        raise EvoacError(
            f"--backend {backend!r} is not allowed; expected one of {', '.join(BACKENDS)}"
        )
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise EvoacError(f"--episodes {episodes!r} is out of range; expected an integer >= 1")
    trained = load_run(run_dir)
    spec = trained.spec
    if backend == "gymnax":
        table = gymnax_returns(trained, episodes, eval_seed, stochastic)
    else:
        table = np.stack(
            [
                gymnasium_returns(
                    trained.policy(seed, stochastic=stochastic, rng=[eval_seed, seed]),
                    trained.run.env_id,
                    episodes,
                    eval_seed,
                    trained_seed=seed,
                )
                for seed in trained.seeds
            ]
        )
    per_seed = []
    for seed, returns in zip(trained.seeds, table, strict=True):
        row = {"seed": seed, "status": trained.status_of(seed), **_describe(returns)}
        row["solved"] = bool(row["mean_return"] >= spec.solve_score)
        per_seed.append(row)
    means = np.asarray([row["mean_return"] for row in per_seed])
    result = {
        "backend": backend,
        "episodes": episodes,
        "greedy": not stochastic,
        "eval_seed": eval_seed,
        "solve_score": spec.solve_score,
        **_describe(table),
        # Standard error of the overall mean, seeds as the unit (episodes within a seed are
        # not independent draws of the population of trained policies).
        "std_error": float(means.std(ddof=1) / math.sqrt(len(means))) if len(means) > 1 else None,
        "solved_rate": float(np.mean([row["solved"] for row in per_seed])),
        "per_seed": per_seed,
    }
    if write:
        _merge_eval_file(trained, result)
    return {"algo": trained.run.algo, "env": trained.run.env_id, **result}


def _merge_eval_file(trained: TrainedRun, result: dict) -> None:
    path = trained.path / EVAL_FILE
    record: dict = {}
    if path.exists():
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            record = {}
        if not isinstance(record, dict):
            record = {}
    record.update({"algo": trained.run.algo, "env": trained.run.env_id, result["backend"]: result})
    atomic_write(path, json.dumps(record, indent=2))


def format_evaluation(result: dict, max_seed_lines: int = 20) -> str:
    """A few lines for the terminal: one per seed (up to `max_seed_lines`), then the total."""
    lines = []
    for row in result["per_seed"][:max_seed_lines]:
        status = f" ({row['status']} in training)" if row.get("status") else ""
        lines.append(
            f"  seed {row['seed']:>4}: mean {row['mean_return']:8.2f}, "
            f"min {row['min_return']:g}, max {row['max_return']:g}{status}"
        )
    if len(result["per_seed"]) > max_seed_lines:
        lines.append(f"  ... {len(result['per_seed']) - max_seed_lines} more seeds in eval.json")
    se = f" ± {result['std_error']:.2f} (s.e. over seeds)" if result["std_error"] else ""
    mode = "greedy" if result["greedy"] else "stochastic"
    n = len(result["per_seed"])
    lines.append(
        f"{result['algo']} on {result['env']} in {result['backend']}, {result['episodes']} "
        f"episodes x {n} seeds ({mode}): mean return {result['mean_return']:.2f}{se}; "
        f"{sum(r['solved'] for r in result['per_seed'])}/{n} seeds reach "
        f"{result['solve_score']:g}"
    )
    return "\n".join(lines)


def render_episode(
    run_dir: str | Path,
    out: str | Path,
    seed: int | None = None,
    episode_seed: int = 0,
    stochastic: bool = False,
    fps: int = 30,
) -> dict:
    """Record one Gymnasium episode of `seed`'s final policy as a GIF at `out`."""
    out = Path(out)
    if out.suffix.lower() != ".gif":
        raise EvoacError(f"--out {str(out)!r} must end in .gif")
    if not out.parent.is_dir():
        raise EvoacError(f"--out {str(out)!r}: directory {str(out.parent)!r} does not exist")
    if isinstance(fps, bool) or not isinstance(fps, int) or not 1 <= fps <= 100:
        raise EvoacError(f"--fps {fps!r} is out of range; expected an integer in 1..100")
    try:
        from PIL import Image
    except ImportError:
        raise EvoacError(f"rendering needs pillow: {RENDER_EXTRA}") from None
    # rgb_array needs no window or sound; without these SDL probes for both and complains.
    for name, value in (("SDL_VIDEODRIVER", "dummy"), ("SDL_AUDIODRIVER", "dummy")):
        os.environ.setdefault(name, value)
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import gymnasium

    policy = load_policy(run_dir, seed, stochastic=stochastic, rng=episode_seed)
    env = make_gymnasium_env(policy.env_id, render_mode="rgb_array")
    frames, total, steps = [], 0.0, 0
    try:
        obs, _ = env.reset(seed=episode_seed)
        frames.append(env.render())
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            frames.append(env.render())
            total += float(reward)
            steps += 1
            done = terminated or truncated
    except gymnasium.error.DependencyNotInstalled:
        raise EvoacError(f"rendering needs pygame: {RENDER_EXTRA}") from None
    finally:
        env.close()
    images = [Image.fromarray(np.asarray(frame)) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(
        buffer,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(1, round(1000 / fps)),
        loop=0,
    )
    # Pillow merges identical consecutive frames (a pole at rest), so count what it wrote.
    buffer.seek(0)
    with Image.open(buffer) as written:
        frames_written = written.n_frames
    try:
        atomic_write(out, buffer.getvalue())
    except OSError as err:
        raise EvoacError(f"--out {str(out)!r} is not writable: {err.strerror or err}") from None
    return {
        "env": policy.env_id,
        "seed": policy.seed,
        "return": total,
        "steps": steps,
        "frames": frames_written,
        "path": out,
    }


__all__ = [
    "BACKENDS",
    "evaluate_run",
    "format_evaluation",
    "gymnasium_returns",
    "gymnax_returns",
    "make_gymnasium_env",
    "render_episode",
]
