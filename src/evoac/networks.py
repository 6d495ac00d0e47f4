"""Actor and critic MLPs, and their fast forward and backward passes."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from evoac import exploration
from evoac.config import option

ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh}

ORTHO_GAINS = {"hidden": float(np.sqrt(2.0)), "policy": 0.01, "value": 1.0}
"""SB3's orthogonal initialisation gains (`ortho_init`): hidden layers, the actor's output
layer, the critic's; biases start at zero."""


def orthogonal(gain: float) -> Callable[..., jax.Array]:
    """flax's `orthogonal(gain)` initialiser (the Q of a Gaussian matrix's QR, R's diagonal
    positive) by Gram-Schmidt, twice per column: a batched LAPACK QR under the seeds' `vmap`
    and `shard_map` wedged XLA's CPU thread pool here (jaxlib 0.10.2), as in `EvosaxES`."""

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        rows, cols = int(np.prod(shape[:-1])), shape[-1]
        tall = (max(rows, cols), min(rows, cols))
        a = jax.random.normal(key, tall, dtype)
        index = jnp.arange(tall[1])

        def column(j, q):
            v = a[:, j]
            for _ in range(2):  # the second pass restores orthogonality lost to rounding
                v = v - q @ jnp.where(index < j, q.T @ v, 0.0)
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        q = jax.lax.fori_loop(0, tall[1], column, jnp.zeros(tall, dtype))
        q = q if rows >= cols else q.T
        return gain * q.reshape(shape)

    return init


def torch_linear_init(fan_in: int) -> Any:
    """torch's `nn.Linear` initialiser for a layer of `fan_in` inputs, for its weights and its
    biases alike: `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` (what an SB3 policy starts from where it
    applies no orthogonal initialisation, as sb3-contrib's ARS)."""
    bound = 1.0 / np.sqrt(fan_in)

    def init(key: jax.Array, shape: tuple, dtype: Any = jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


@dataclass(frozen=True)
class InitSettings:
    ortho_init: bool = option(
        False, "orthogonal initialisation, SB3's gains: sqrt(2) hidden, 0.01 policy, 1 value"
    )


class MLP(nn.Module):
    """Dense layers with a hidden activation and a linear output of `out_dim` units.

    With `obs_norm`, the input is first normalised by running statistics held in the
    non-trainable variable collection `"obs_norm"` (see `evoac.exploration`); gradients do not
    reach them, and the `"params"` are initialised exactly as without it.

    With `log_std_init` (a Gaussian actor), the `"params"` also hold a state-independent
    `"log_std"` vector of `out_dim` entries, initialised to that value, and the output is
    `[..., 2 * out_dim]`: the linear layer's means, then `log_std` broadcast beside them.
    """

    hidden_sizes: Sequence[int]
    out_dim: int
    activation: str = "relu"
    obs_norm: bool = False
    obs_norm_clip: float = 10.0
    log_std_init: float | None = None
    output_gain: float | None = None
    """Orthogonal initialisation: the output layer's gain (the hidden layers' `sqrt(2)`);
    None: flax's default initialisers."""
    sde: bool = False
    """gSDE (with `log_std_init`): the output is `[means, latent, log_std]`, the last hidden
    layer's activations (no gradient: SB3's `learn_features=False`) and a `[latent * out_dim]`
    log-std matrix, flattened (`distributions.StateDependentGaussian`)."""
    torch_init: bool = False
    """Every layer's weights and biases as torch's `nn.Linear` draws them (`torch_linear_init`),
    in place of flax's default initialisers (LeCun-normal weights, zero biases)."""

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
        hidden, output = {}, {}
        if self.output_gain is not None:
            hidden = {"kernel_init": orthogonal(ORTHO_GAINS["hidden"])}
            output = {"kernel_init": orthogonal(self.output_gain)}
        for size in self.hidden_sizes:
            x = act(nn.Dense(size, **(self._torch_inits(x) or hidden))(x))
        out = nn.Dense(self.out_dim, **(self._torch_inits(x) or output))(x)
        if self.log_std_init is None:
            return out
        init = nn.initializers.constant(self.log_std_init)
        if self.sde:
            log_std = self.param(LOG_STD, init, (x.shape[-1] * self.out_dim,))
            latent = jax.lax.stop_gradient(x)
            shape = out.shape[:-1] + log_std.shape
            return jnp.concatenate([out, latent, jnp.broadcast_to(log_std, shape)], -1)
        return with_log_std(out, self.param(LOG_STD, init, (self.out_dim,)))

    def _torch_inits(self, x: jax.Array) -> dict:
        """With `torch_init`, the initialisers of a layer whose input is `x`; else none."""
        if not self.torch_init:
            return {}
        init = torch_linear_init(x.shape[-1])
        return {"kernel_init": init, "bias_init": init}


LOG_STD = "log_std"
"""The name of a Gaussian actor's log-std parameter in its `"params"`."""


def with_log_std(means: jax.Array, log_std: jax.Array) -> jax.Array:
    """`[..., d]` means and a `[d]` log-std as one `[..., 2d]` output."""
    return jnp.concatenate([means, jnp.broadcast_to(log_std, means.shape)], -1)


def make_actor(
    hidden_sizes: Sequence[int],
    out_dim: int,
    activation: str = "relu",
    obs_norm: bool = False,
    obs_norm_clip: float = 10.0,
    log_std_init: float | None = None,
    output_gain: float | None = None,
    sde: bool = False,
    torch_init: bool = False,
) -> MLP:
    """Policy network: the MLP outputs the parameters of the action distribution
    (`evoac.distributions`): a categorical's logits, one per action (`out_dim` of them), or a
    Gaussian's `out_dim` means and its log-std parameter (with `log_std_init`)."""
    return MLP(
        tuple(hidden_sizes), out_dim, activation, obs_norm, obs_norm_clip, log_std_init,
        output_gain, sde, torch_init,
    )  # fmt: skip


def make_critic(
    hidden_sizes: Sequence[int],
    activation: str = "relu",
    obs_norm: bool = False,
    obs_norm_clip: float = 10.0,
    output_gain: float | None = None,
) -> MLP:
    """State-value function; the paper's has one hidden layer of 10 ReLU units."""
    return MLP(tuple(hidden_sizes), 1, activation, obs_norm, obs_norm_clip, None, output_gain)


def actor_and_critic(config: Any, distribution: Any) -> tuple[MLP, MLP]:
    """The actor (outputs and options for `distribution`) and the critic that an
    actor-critic learner's `config` (`actor_hidden`, `critic_hidden`, `activation`,
    `obs_norm`, `obs_norm_clip`, `ortho_init`) asks for."""
    norm = (config.obs_norm, config.obs_norm_clip)
    ortho = config.ortho_init
    actor = make_actor(
        config.actor_hidden,
        distribution.out_dim,
        config.activation,
        *norm,
        **distribution.actor_options,
        output_gain=ORTHO_GAINS["policy"] if ortho else None,
    )
    critic_gain = ORTHO_GAINS["value"] if ortho else None
    return actor, make_critic(config.critic_hidden, config.activation, *norm, critic_gain)


def init_params(net: MLP, key: jax.Array, obs_dim: int) -> Any:
    return net.init(key, jnp.zeros((obs_dim,)))


def apply(net: MLP, variables: Any, x: jax.Array) -> jax.Array:
    """`net.apply(variables, x)`, in the `(net, variables, x)` form `forward` has."""
    return net.apply(variables, x)


def output_layer(net: MLP) -> str:
    """The name of `net`'s last (linear) layer in its `"params"`."""
    return f"Dense_{len(net.hidden_sizes)}"


def param_template(net: MLP, obs_dim: int) -> Any:
    """Zeros shaped like `init_params(net, ...)`, made without running the initialisers (an
    eager flax init compiles a few dozen small programs: half a second per algorithm)."""
    shapes = jax.eval_shape(lambda key: init_params(net, key, obs_dim), jax.random.PRNGKey(0))
    return jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), shapes)


FEW = 8
"""Layer widths up to this are unrolled into one multiply-add or sum per unit."""


def _dense_without_dot(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """`x @ kernel + bias` as elementwise multiply-adds (see `forward`)."""
    if kernel.shape[0] <= FEW:  # a few inputs (the observation): one multiply-add per input
        return bias + sum(x[..., i, None] * kernel[i] for i in range(kernel.shape[0]))
    return (x[..., :, None] * kernel).sum(-2) + bias


def forward(net: MLP, variables: Any, x: jax.Array) -> jax.Array:
    """`net.apply(variables, x)` without dot products, for evaluation and ES candidates.

    An evaluation runs one policy's weights on many episodes side by side; there XLA's CPU
    dot is slower than multiply-adds, which fuse into the layers' other elementwise work
    (evaluations and ES candidates ran faster so; benchmarks/LOG.md). Gradients must go
    through `net.apply` or `batch_apply` (the backward of these multiply-adds is far slower).
    They agree to rounding. A gSDE actor (`net.sde`) runs `net.apply`.
    """
    if net.sde:
        return net.apply(variables, x)
    if net.obs_norm:
        x = exploration.normalize(variables[exploration.OBS_NORM], x, net.obs_norm_clip)
    layers = variables["params"]
    act = ACTIVATIONS[net.activation]
    for i in range(len(net.hidden_sizes)):
        x = act(_dense_without_dot(x, **layers[f"Dense_{i}"]))
    out = _dense_without_dot(x, **layers[f"Dense_{len(net.hidden_sizes)}"])
    return out if net.log_std_init is None else with_log_std(out, layers[LOG_STD])


ACTIVATION_GRADS = {  # the derivative from the activation's output (all the backward keeps)
    "relu": lambda y: (y > 0).astype(y.dtype),
    "tanh": lambda y: 1.0 - y * y,
}


def _dense(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """`x @ kernel + bias` over a batch of steps, in the form XLA's CPU runs fastest."""
    n_in, n_out = kernel.shape
    if n_in <= FEW:
        return bias + sum(x[..., i, None] * kernel[i] for i in range(n_in))
    if n_out <= FEW:
        return bias + jnp.stack([(x * kernel[:, k]).sum(-1) for k in range(n_out)], -1)
    return x @ kernel + bias


def _dense_grads(
    x: jax.Array, dy: jax.Array, kernel: jax.Array, need_dx: bool
) -> tuple[jax.Array, jax.Array, jax.Array | None]:
    """Gradients of `_dense` for the output cotangent `dy`: kernel, bias, and (if asked) x.

    The kernel's gradient is a contraction over every step: one dot, which XLA's CPU runs
    far faster than products and sums per unit (those products are written out whole before
    a reduction reads them).
    """
    steps = tuple(range(x.ndim - 1))
    dkernel = jnp.tensordot(x, dy, axes=(steps, steps))
    dx = dy @ kernel.T if need_dx else None
    return dkernel, dy.sum(steps), dx


def batch_apply(net: MLP) -> Any:
    """`net.apply` for a batch of steps under a gradient, with a hand-written backward.

    `fn(variables, x)` equals `net.apply(variables, x)` to rounding, and so does its gradient
    with respect to the `"params"` (zero for the `"obs_norm"` statistics, as with `apply`; no
    gradient reaches `x`). The forward runs each layer as `_dense` does (multiply-adds where
    a side is narrow, whose autodiff would be slow); the backward reuses the forward's layer
    inputs and takes every contraction as one dot (`_dense_grads`), faster than autodiff of
    `apply` (benchmarks/LOG.md).
    """
    if net.sde:  # its latent output and log-std matrix: flax's autodiff
        return net.apply
    act, act_grad = ACTIVATIONS[net.activation], ACTIVATION_GRADS[net.activation]
    depth = len(net.hidden_sizes)

    gaussian = net.log_std_init is not None

    def run(variables: Any, x: jax.Array) -> tuple[jax.Array, list]:
        if net.obs_norm:
            x = exploration.normalize(variables[exploration.OBS_NORM], x, net.obs_norm_clip)
        inputs = []
        for i in range(depth + 1):
            inputs.append(x)
            x = _dense(x, **variables["params"][f"Dense_{i}"])
            if i < depth:
                x = act(x)
        if gaussian:
            x = with_log_std(x, variables["params"][LOG_STD])
        return x, inputs

    @jax.custom_vjp
    def fn(variables: Any, x: jax.Array) -> jax.Array:
        return run(variables, x)[0]

    def forward_pass(variables, x):
        out, inputs = run(variables, x)
        return out, (variables, inputs)

    def backward_pass(residuals, dy):
        variables, inputs = residuals
        grads = {}
        if gaussian:  # the log-std is broadcast over the steps: its gradient sums over them
            dy, d_log_std = dy[..., : net.out_dim], dy[..., net.out_dim :]
            grads[LOG_STD] = d_log_std.sum(tuple(range(dy.ndim - 1)))
        for i in reversed(range(depth + 1)):
            kernel = variables["params"][f"Dense_{i}"]["kernel"]
            dkernel, dbias, dx = _dense_grads(inputs[i], dy, kernel, need_dx=i > 0)
            grads[f"Dense_{i}"] = {"kernel": dkernel, "bias": dbias}
            if i > 0:  # inputs[i] is the previous layer's activation output
                dy = dx * act_grad(inputs[i])
        cotangents = jax.tree.map(jnp.zeros_like, variables) | {"params": grads}
        return cotangents, None

    fn.defvjp(forward_pass, backward_pass)
    return fn
