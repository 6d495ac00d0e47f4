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


def _dense_without_dot(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """`x @ kernel + bias` as elementwise multiply-adds (see `forward`)."""
    if kernel.shape[0] <= 8:  # a few inputs (the observation): one multiply-add per input
        return bias + sum(x[..., i, None] * kernel[i] for i in range(kernel.shape[0]))
    return (x[..., :, None] * kernel).sum(-2) + bias


def forward(net: MLP, variables: Any, x: jax.Array) -> jax.Array:
    """`net.apply(variables, x)` without dot products, for evaluation episodes.

    An evaluation runs one policy's weights on many episodes side by side; there XLA's CPU
    dot is slower than multiply-adds, which fuse into the layers' other elementwise work:
    es-best's evaluation at 100 seeds ran 1.2x to 1.3x as fast this way. Where every lane has
    its own weights (candidates, learners) the two run alike, and gradients must go through
    `net.apply` (the backward of these multiply-adds is far slower). They agree to rounding.
    """
    if net.obs_norm:
        x = exploration.normalize(variables[exploration.OBS_NORM], x, net.obs_norm_clip)
    layers = variables["params"]
    act = ACTIVATIONS[net.activation]
    for i in range(len(net.hidden_sizes)):
        x = act(_dense_without_dot(x, **layers[f"Dense_{i}"]))
    return _dense_without_dot(x, **layers[f"Dense_{len(net.hidden_sizes)}"])


def choose_action(logits: jax.Array, key: jax.Array, greedy: bool) -> jax.Array:
    """Sample from the categorical policy of `logits`, or take its most likely action."""
    if greedy:
        return jnp.argmax(logits, axis=-1)
    return jax.random.categorical(key, logits)


def act(actor: MLP, params: Any, obs: jax.Array, key: jax.Array, greedy: bool) -> jax.Array:
    """Sample an action from the categorical policy, or take its most likely action."""
    return choose_action(actor.apply(params, obs), key, greedy)
