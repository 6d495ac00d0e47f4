"""Actor and critic MLPs, and the policy functions built on them."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh}


class MLP(nn.Module):
    """Dense layers with a hidden activation and a linear output of `out_dim` units."""

    hidden_sizes: Sequence[int]
    out_dim: int
    activation: str = "relu"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for size in self.hidden_sizes:
            x = act(nn.Dense(size)(x))
        return nn.Dense(self.out_dim)(x)


def make_actor(hidden_sizes: Sequence[int], num_actions: int, activation: str = "relu") -> MLP:
    """Categorical policy: the MLP outputs one logit per action."""
    return MLP(tuple(hidden_sizes), num_actions, activation)


def make_critic(hidden_sizes: Sequence[int], activation: str = "relu") -> MLP:
    """State-value function; the paper's has one hidden layer of 10 ReLU units."""
    return MLP(tuple(hidden_sizes), 1, activation)


def init_params(net: MLP, key: jax.Array, obs_dim: int) -> Any:
    return net.init(key, jnp.zeros((obs_dim,)))


def act(actor: MLP, params: Any, obs: jax.Array, key: jax.Array, greedy: bool) -> jax.Array:
    """Sample an action from the categorical policy, or take its most likely action."""
    logits = actor.apply(params, obs)
    if greedy:
        return jnp.argmax(logits, axis=-1)
    return jax.random.categorical(key, logits)
