"""evoac: hybrid evolution strategies + actor-critic reinforcement learning in JAX.

    run = evoac.train("a2c", env="CartPole-v0", seeds=5, max_episodes=300)  # -> evoac.Run
    run.summary, run.per_seed, run.curves, run.policy(seed=0), run.save("runs/a2c")
    evoac.load_run("runs/a2c"); evoac.load_policy("runs/a2c", seed=0)
    evoac.register_env("Corridor-v0", make, solve_score=0.9)  # your own gymnax env

Importing evoac changes nothing global and loads no JAX until one of these is used.
`evoac.configure_jax()`, called before importing jax (the `evoac` command calls it), gives
JAX one CPU device per core and evoac's XLA flags.
"""

from evoac.jax_setup import configure_jax

__version__ = "0.1.0"

# Lazy, so that `import evoac` stays cheap (no JAX) until one of them is asked for.
_LAZY = {
    "EvoacError": "evoac.errors",
    "Run": "evoac.api",
    "load_policy": "evoac.policy",
    "load_run": "evoac.api",
    "register_env": "evoac.envs",
    "train": "evoac.api",
}
__all__ = ["__version__", "configure_jax", *sorted(_LAZY)]


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'evoac' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
