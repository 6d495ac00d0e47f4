"""evoac: hybrid evolution strategies + actor-critic reinforcement learning in JAX."""

from typing import Any

from evoac._xla_flags import add_xla_cpu_flags

add_xla_cpu_flags()  # before any evoac module imports JAX; cheap, imports no JAX itself

__version__ = "0.1.0"
__all__ = ["__version__", "load_policy"]


def __getattr__(name: str) -> Any:
    # Lazy, so that `import evoac` stays cheap (no JAX) until a policy is asked for.
    if name == "load_policy":
        from evoac.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'evoac' has no attribute {name!r}")
