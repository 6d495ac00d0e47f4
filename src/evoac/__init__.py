"""evoac: hybrid evolution strategies + actor-critic reinforcement learning in JAX."""

from typing import Any

__version__ = "0.1.0"
__all__ = ["__version__", "load_policy"]


def __getattr__(name: str) -> Any:
    # Lazy, so that `import evoac` stays cheap (no JAX) until a policy is asked for.
    if name == "load_policy":
        from evoac.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'evoac' has no attribute {name!r}")
