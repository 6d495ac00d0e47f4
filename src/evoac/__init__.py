"""evoac: hybrid evolution strategies + actor-critic reinforcement learning in JAX.

Importing evoac changes nothing global. `evoac.configure_jax()`, called before importing jax
(the `evoac` command calls it), gives JAX one CPU device per core and evoac's XLA flags.
"""

from evoac.jax_setup import configure_jax

__version__ = "0.1.0"
__all__ = ["__version__", "configure_jax", "load_policy"]


def __getattr__(name: str) -> object:
    # Lazy, so that `import evoac` stays cheap (no JAX) until a policy is asked for.
    if name == "load_policy":
        from evoac.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'evoac' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
