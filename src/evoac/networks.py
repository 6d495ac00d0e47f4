"""Actor and critic MLPs, and the policy functions built on them."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from evoac import exploration

ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh}


class MLP(nn.Module):
    """Dense layers with a hidden activation and a linear output of `out_dim` units.

    With `obs_norm`, the input is first normalised by running statistics held in the
    non-trainable variable collection `"obs_norm"` (see `evoac.exploration`); gradients do not
    reach them, and the `"params"` are initialised exactly as without it.
    """

    hidden_sizes: Sequence[int]
    out_dim: int
    activation: str = "relu"
    obs_norm: bool = False
    obs_norm_clip: float = 10.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        if self.obs_norm:
            init = exploration.obs_stats_init(x.shape[-1])
            stats = {
                name: self.variable(exploration.OBS_NORM, name, lambda v=value: v).value
                for name, value in init.items()
            }
            x = exploration.normalize(jax.lax.stop_gradient(stats), x, self.obs_norm_clip)
        for size in self.hidden_sizes:
            x = act(nn.Dense(size)(x))
        return nn.Dense(self.out_dim)(x)


def make_actor(
    hidden_sizes: Sequence[int],
    num_actions: int,
    activation: str = "relu",
    obs_norm: bool = False,
    obs_norm_clip: float = 10.0,
) -> MLP:
    """Categorical policy: the MLP outputs one logit per action."""
    return MLP(tuple(hidden_sizes), num_actions, activation, obs_norm, obs_norm_clip)


def make_critic(
    hidden_sizes: Sequence[int],
    activation: str = "relu",
    obs_norm: bool = False,
    obs_norm_clip: float = 10.0,
) -> MLP:
    """State-value function; the paper's has one hidden layer of 10 ReLU units."""
    return MLP(tuple(hidden_sizes), 1, activation, obs_norm, obs_norm_clip)


def init_params(net: MLP, key: jax.Array, obs_dim: int) -> Any:
    return net.init(key, jnp.zeros((obs_dim,)))


def act(actor: MLP, params: Any, obs: jax.Array, key: jax.Array, greedy: bool) -> jax.Array:
    """Sample an action from the categorical policy, or take its most likely action."""
    logits = actor.apply(params, obs)
    if greedy:
        return jnp.argmax(logits, axis=-1)
    return jax.random.categorical(key, logits)
