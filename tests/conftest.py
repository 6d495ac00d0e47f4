"""Shared fixtures: small, cheap, and real (gymnax envs, JAX keys)."""

import _thread
import signal
import threading
import time

import evoac

# Two CPU devices on any machine, so that the runner's split of seeds over devices is tested,
# and evoac's XLA flags, as `evoac` runs: before anything imports JAX. The `evoac` processes
# the tests start inherit them (XLA_FLAGS), so they compile as this one does.
evoac.configure_jax(cpu_devices=2)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from evoac.analysis import RunResults  # noqa: E402
from evoac.envs import make_env  # noqa: E402
from evoac.runner import enable_compilation_cache  # noqa: E402

# The on-disk cache of compiled programs that every `Trainer` turns on (`~/.cache/evoac/jax`,
# or `$EVOAC_COMPILATION_CACHE`), on from the start: the tests that jit an algorithm's step
# themselves compile as a run does, once, instead of only once the first run in this process
# turned it on. The cache keys a program by its HLO, compile options and JAX version.
enable_compilation_cache()


@pytest.fixture(scope="session")
def cartpole():
    """`(env, env_params, spec)` of CartPole-v0, the paper's 200-step task."""
    return make_env("CartPole-v0")


@pytest.fixture(scope="session")
def pendulum():
    """`(env, env_params, spec)` of Pendulum-v1, the continuous-action task."""
    return make_env("Pendulum-v1")


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


@pytest.fixture
def ctrl_c_after_first_checkpoint():
    """`interrupt(train_call, out)`: run `train_call()` and press Ctrl-C (a real
    KeyboardInterrupt in the main thread) as soon as `out` holds its first checkpoint."""
    from evoac.runner import CHECKPOINT_FILE

    def interrupt(train_call, out):
        # `interrupt_main` acts only through Python's SIGINT handler, which a process started
        # as a background job (`pytest ... &`) does not have: SIGINT comes in ignored.
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            press_ctrl_c(train_call, out)
        finally:
            signal.signal(signal.SIGINT, previous)

    def press_ctrl_c(train_call, out):
        caught = threading.Event()

        def watch():
            while not (out / CHECKPOINT_FILE).exists():
                time.sleep(0.002)
            # Python discards a KeyboardInterrupt that lands in a garbage-collection callback
            # (JAX registers one), as it can a real Ctrl-C: press again until one is caught.
            while not caught.is_set():
                _thread.interrupt_main()
                caught.wait(0.02)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        with pytest.raises(KeyboardInterrupt):
            try:
                train_call()
                time.sleep(60)  # only reached if the run finished first; the caller's checks fail
            except KeyboardInterrupt:
                caught.set()
                raise
        watcher.join()

    return interrupt


def finished_run(algo, per_iteration, hits, solves, budget_iterations, variant="", steps=10):
    """A finished run whose seed i first hits at iteration hits[i] and passes its evaluations
    from iteration solves[i] on (None: never); every seed trains its whole budget."""
    num_seeds, its = len(hits), budget_iterations
    iteration = np.arange(1, its + 1, dtype=float)
    episodes = np.tile(iteration * per_iteration, (num_seeds, 1))
    evaluation = np.array(
        [np.where(iteration >= (s or its + 1), 200.0, 100.0) for s in solves], dtype=float
    )
    per_seed = [
        {
            "seed": i,
            "first_hit_episodes": None if h is None else h * per_iteration,
            "first_hit_iteration": h,
            "first_hit_steps": None if h is None else h * per_iteration * steps,
            "solved_episodes": None if s is None else s * per_iteration,
            "solved_iteration": s,
            "solved_steps": None if s is None else s * per_iteration * steps,
            "train_episodes": its * per_iteration,
            "iterations": its,
            "train_steps": its * per_iteration * steps,
            "status": "budget",
        }
        for i, (h, s) in enumerate(zip(hits, solves, strict=True))
    ]
    summary = {
        "algo": algo,
        "preset": "paper",
        "variant": variant or "sampled",
        "variants": ["greedy", "sampled"] if variant else ["sampled"],
        "env": "CartPole-v0",
        "seeds": list(range(num_seeds)),
        "solve_score": 195.0,
        "max_episodes": its * per_iteration,
        "episodes_per_iteration": per_iteration,
        "per_seed": per_seed,
    }
    curves = {
        "train_episodes": episodes,
        "train_steps": episodes * steps,
        "eval_return_mean": evaluation,
        "confirm_return_mean": np.full_like(evaluation, np.nan),
    }
    return RunResults(None, summary, {}, iteration.astype(int), curves)


@pytest.fixture(scope="session")
def make_run():
    """`make_run(algo, per_iteration, hits, solves, budget_iterations, variant="")`: the
    results of a finished run built by hand (see `finished_run`)."""
    return finished_run


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """3 seeds of A2C trained briefly: policies whose returns still vary (about 10 to 150)."""
    from evoac.algorithms.registry import build_config
    from evoac.runner import RunConfig, train

    out = tmp_path_factory.mktemp("trained") / "a2c"
    run = RunConfig(
        algo="a2c", num_seeds=3, max_episodes=60, eval_every=20, eval_episodes=5,
        early_stop=False,
    )  # fmt: skip
    train(run, build_config("a2c"), out=out, progress=False)
    return out
