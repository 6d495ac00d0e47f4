"""evoac: hybrid evolution strategies + actor-critic reinforcement learning in JAX."""

__version__ = "0.1.0"
