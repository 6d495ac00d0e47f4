"""Action distributions: the one place that knows the type of an action.

An actor network outputs `distribution.out_dim` numbers per observation, the parameters of a
distribution over actions; everything that turns them into actions, log-probabilities or
entropies goes through the distribution, on three levels:

- on outputs: `sample`, `mode`, `log_prob`, `entropy`, `log_prob_and_entropy`;
- on a network: `act` (one action, for rollouts and evaluation) and `log_prob_and_entropy_fn`
  (a learner's batch of steps), which may rewrite the network's last layer to go faster;
- on the host: `numpy_action`, for `evoac.Policy` outside JAX.

`Categorical` (discrete actions, one logit each) and `DiagonalGaussian` (a box of continuous
actions: a mean per dimension from the network, a state-independent log-std beside it) have
the same methods; `for_env` picks the one of an env's action space.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from evoac import networks
from evoac.config import FieldError, option
from evoac.envs import box_bounds, is_continuous
from evoac.errors import EvoacError

Apply = Callable[[Any, Any, jax.Array], jax.Array]
"""`apply(net, variables, obs) -> outputs`: `networks.apply`, `networks.forward`, ..."""


@runtime_checkable
class Distribution(Protocol):
    """What evoac needs of an action distribution (see the module docstring)."""

    out_dim: int

    def sample(self, key: jax.Array, outputs: jax.Array) -> jax.Array: ...

    def mode(self, outputs: jax.Array) -> jax.Array: ...

    def log_prob_and_entropy(
        self, outputs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array]: ...

    def act(
        self, net: Any, variables: Any, obs: jax.Array, key: jax.Array, greedy: bool, apply: Apply
    ) -> jax.Array: ...

    def log_prob_and_entropy_fn(self, net: Any, batch_apply: Callable[[Any], Apply]) -> Any: ...

    def numpy_action(self, outputs: np.ndarray, rng: np.random.Generator | None) -> Any: ...

    @property
    def actor_options(self) -> dict[str, Any]: ...


@jax.custom_jvp
def two_action_log_prob_and_entropy(
    difference: jax.Array, took_second: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`log pi(a|s)` and the entropy of a two-action policy from its logit difference
    `d = logit 1 - logit 0`: `log p1 = -softplus(-d)`, `log p0 = -softplus(d)`.

    The derivatives are written out, `d log pi(a) / dd = [a = 1] - p1` and
    `d entropy / dd = -p1 p0 d`: autodiff of the softplus and sigmoid takes two more
    exponentials and their guards per step (the largest kernel of an A2C update).
    """
    log_p1, log_p0 = -jax.nn.softplus(-difference), -jax.nn.softplus(difference)
    p1 = jax.nn.sigmoid(difference)
    entropy = -(p1 * log_p1 + (1.0 - p1) * log_p0)
    return jnp.where(took_second, log_p1, log_p0), entropy


@two_action_log_prob_and_entropy.defjvp
def _two_action_jvp(primals: tuple, tangents: tuple) -> tuple:
    difference, took_second = primals
    outputs = two_action_log_prob_and_entropy(difference, took_second)
    p1 = jax.nn.sigmoid(difference)
    d_difference = tangents[0]
    d_taken = (took_second.astype(p1.dtype) - p1) * d_difference
    d_entropy = -(p1 * (1.0 - p1) * difference) * d_difference
    return outputs, (d_taken, d_entropy)


def fold_two_actions(net: Any, variables: Any) -> tuple[Any, Any]:
    """A two-action actor as a one-output network: the second logit minus the first.

    Returns `(net, variables)` of the folded network, whose last layer is the difference of
    the two columns of the actor's.
    """
    last = networks.output_layer(net)
    kernel, bias = variables["params"][last]["kernel"], variables["params"][last]["bias"]
    difference = {"kernel": kernel[:, 1:] - kernel[:, :1], "bias": bias[1:] - bias[:1]}
    return net.clone(out_dim=1), variables | {"params": variables["params"] | {last: difference}}


class Acting:
    """Acting from a network's outputs, shared by the distributions: each gives `sample` and
    `mode`, and may act greedily without the full outputs (`greedy_shortcut`)."""

    def action(self, outputs: jax.Array, key: jax.Array, greedy: bool) -> jax.Array:
        """`mode(outputs)` if `greedy`, else `sample(key, outputs)`."""
        return self.mode(outputs) if greedy else self.sample(key, outputs)

    def act(
        self,
        net: Any,
        variables: Any,
        obs: jax.Array,
        key: jax.Array,
        greedy: bool,
        apply: Apply = networks.apply,
    ) -> jax.Array:
        """The action of `net` with `variables` at `obs`, its outputs computed by `apply`.

        `apply=networks.forward` (multiply-adds) for one policy over many episodes, the
        default `networks.apply` elsewhere.
        """
        shortcut = self.greedy_shortcut(net, variables, obs, apply) if greedy else None
        if shortcut is not None:
            return shortcut
        return self.action(apply(net, variables, obs), key, greedy)

    def greedy_shortcut(self, net: Any, variables: Any, obs: jax.Array, apply: Apply) -> Any:
        """The greedy action computed more cheaply than from the outputs, or None."""
        return None

    resample_every: int = 0
    """Exploration noise held across steps (gSDE): steps between fresh draws within a
    rollout (0: once per rollout); `draw_noise` is None for a distribution with none."""

    def draw_noise(self, key: jax.Array, batch: int) -> Any:
        """Fresh exploration noise for `batch` envs, or None where each sample draws its own."""
        return None

    def sample_with_noise(self, key: jax.Array, outputs: jax.Array, noise: Any) -> jax.Array:
        """A sample that uses the held `noise` (from `draw_noise`); `sample` where None."""
        return self.sample(key, outputs)


def _sign_action(difference: jax.Array) -> jax.Array:
    """Action 1 where its logit is the larger, else 0 (`argmax` also breaks ties to 0)."""
    return (difference[..., 0] > 0).astype(jnp.int32)


@dataclass(frozen=True)
class Categorical(Acting):
    """`num_actions` discrete actions, one logit each (a softmax policy).

    With two actions the softmax depends only on the difference of the two logits, so the
    actor's last layer folds into one output (`fold_two_actions`) wherever the logits
    themselves are not needed: the greedy action is the sign of the difference (a tie goes
    to action 0, as with `argmax`), and the log-probabilities and entropy are logistic in it
    (`two_action_log_prob_and_entropy`). One sum over the hidden units per step instead of
    two, in the forward and the backward (benchmarks/LOG.md).
    """

    num_actions: int

    @property
    def out_dim(self) -> int:
        return self.num_actions

    @property
    def actor_options(self) -> dict[str, Any]:
        """What `networks.make_actor` needs beyond `out_dim`: nothing for logits."""
        return {}

    @property
    def folds(self) -> bool:
        """Whether the two-action fold applies."""
        return self.num_actions == 2

    def sample(self, key: jax.Array, logits: jax.Array) -> jax.Array:
        return jax.random.categorical(key, logits)

    def mode(self, logits: jax.Array) -> jax.Array:
        """The most likely action (ties to the first)."""
        return jnp.argmax(logits, axis=-1)

    def log_prob_and_entropy(
        self, logits: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """`log pi(a|s)` of `actions` and the entropy, for logits `[..., num_actions]`."""
        log_probs = jax.nn.log_softmax(logits)
        taken = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
        return taken, -(jnp.exp(log_probs) * log_probs).sum(-1)

    def log_prob(self, logits: jax.Array, actions: jax.Array) -> jax.Array:
        return self.log_prob_and_entropy(logits, actions)[0]

    def entropy(self, logits: jax.Array) -> jax.Array:
        log_probs = jax.nn.log_softmax(logits)
        return -(jnp.exp(log_probs) * log_probs).sum(-1)

    def greedy_shortcut(self, net: Any, variables: Any, obs: jax.Array, apply: Apply) -> Any:
        """With two actions: the sign of the folded network's one output."""
        if self.folds:
            return _sign_action(apply(*fold_two_actions(net, variables), obs))
        return None

    def log_prob_and_entropy_fn(
        self, net: Any, batch_apply: Callable[[Any], Apply] = networks.batch_apply
    ) -> Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]:
        """`fn(variables, obs, actions) -> (log_prob, entropy)` at every step of a batch.

        `batch_apply(net)` makes the forward pass a gradient goes through (built once here).
        """
        if self.folds:
            folded = batch_apply(net.clone(out_dim=1))

            def two_actions(variables, obs, actions):
                difference = folded(fold_two_actions(net, variables)[1], obs)[..., 0]
                return two_action_log_prob_and_entropy(difference, actions == 1)

            return two_actions
        forward = batch_apply(net)
        return lambda variables, obs, actions: self.log_prob_and_entropy(
            forward(variables, obs), actions
        )

    def probabilities_numpy(self, logits: np.ndarray) -> np.ndarray:
        z = np.exp(logits - logits.max(-1, keepdims=True))
        return z / z.sum(-1, keepdims=True)

    def numpy_action(
        self, logits: np.ndarray, rng: np.random.Generator | None = None
    ) -> int | np.ndarray:
        """The most likely action (int, or int64 array for a batch), or with `rng` a draw
        (Gumbel-max: the argmax of the logits plus Gumbel noise)."""
        if rng is not None:
            logits = logits + rng.gumbel(size=logits.shape)
        actions = logits.argmax(-1)
        return int(actions) if actions.ndim == 0 else actions.astype(np.int64)


LOG_STD_INIT = 0.0
"""Default initial log-std of a Gaussian policy: std 1, as Stable-Baselines3 and CleanRL start."""


@dataclass(frozen=True)
class ActionSettings:
    """Config fields that apply to one action type only (checked by `for_env`)."""

    log_std_init: float = option(
        LOG_STD_INIT,
        "continuous actions: initial log-std of the Gaussian policy (state-independent, "
        "trained with the actor; with use_sde, of the exploration matrix)",
    )
    use_sde: bool = option(
        False,
        "continuous actions: gSDE, noise = latent features x a matrix held across steps "
        "(Raffin et al. 2021, SB3's use_sde)",
    )
    sde_sample_freq: int = option(
        -1, "use_sde: steps between fresh noise matrices (-1: once per rollout, SB3's)", low=-1
    )
    action_squash: str = option(
        "clip",
        "continuous actions: clip (the env clips a Gaussian sample) or tanh (a tanh-squashed "
        "Gaussian scaled to the bounds)",
        choices=("clip", "tanh"),
    )


CONTINUOUS_ONLY = ("log_std_init", "action_squash", "use_sde", "sde_sample_freq")
"""`ActionSettings` fields that discrete action spaces refuse away from their defaults."""


TANH_EPS = 1e-6
"""How far inside +-1 a squashed action is kept before atanh (the bounds map to infinity)."""


@dataclass(frozen=True)
class DiagonalGaussian(Acting):
    """A box of continuous actions: independent normals, one per dimension.

    The actor's linear layer gives the means (`out_dim` = the action dims) and its
    `"log_std"` parameter (`networks.MLP` with `log_std_init`) the state-independent log-std;
    the network's outputs are `[..., 2 * dims]`, means then log-std. Samples are unbounded:
    log-probabilities are those of the unclipped sample (the PPO / Stable-Baselines3
    convention), and the env sees the action clipped to `[low, high]` (`envs.ClipActions`;
    `numpy_action` clips for a host env). The greedy action is the mean.

    With `squash="tanh"` the action is `center + half_width * tanh(u)` of a Gaussian draw `u`,
    inside the bounds (which must then be finite); its log-probability has the change of
    variables (`log N(u) - sum log(half_width * (1 - tanh(u)**2))`, with `u` recovered by
    atanh, as in SAC), and the entropy is the pre-squash Gaussian's (the squashed one has no
    closed form). The greedy action is the squashed mean.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    log_std_init: float = LOG_STD_INIT
    squash: str = "clip"

    def __post_init__(self) -> None:
        if self.squash not in ("clip", "tanh"):
            raise EvoacError(f"action_squash={self.squash!r} is not one of clip, tanh")
        if self.squash == "tanh" and not np.isfinite(self.low + self.high).all():
            raise EvoacError(
                "action_squash=tanh needs finite action bounds; this env's are "
                f"{self.low}..{self.high} (use action_squash=clip)"
            )

    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        """`(center, half_width)` of the bounds, float32."""
        low, high = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
        return (high + low) / 2, (high - low) / 2

    def _squashed(self, u: jax.Array) -> jax.Array:
        if self.squash == "clip":
            return u
        center, half = self._box()
        return center + half * jnp.tanh(u)

    @property
    def out_dim(self) -> int:
        return len(self.low)

    @property
    def actor_options(self) -> dict[str, Any]:
        return {"log_std_init": self.log_std_init}

    def split(self, outputs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`(mean, log_std)` of outputs `[..., 2 * dims]`."""
        return outputs[..., : self.out_dim], outputs[..., self.out_dim :]

    def sample(self, key: jax.Array, outputs: jax.Array) -> jax.Array:
        mean, log_std = self.split(outputs)
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return self._squashed(mean + jnp.exp(log_std) * noise)

    def mode(self, outputs: jax.Array) -> jax.Array:
        """The mean action (squashed with tanh)."""
        return self._squashed(self.split(outputs)[0])

    def log_prob(self, outputs: jax.Array, actions: jax.Array) -> jax.Array:
        """`log pi(a|s)`: the sum over the action dims of each normal's log-density (tanh: of
        the pre-squash draw, less the log-Jacobian of the squash)."""
        mean, log_std = self.split(outputs)
        correction = 0.0
        if self.squash == "tanh":
            center, half = self._box()
            y = jnp.clip((actions - center) / half, -1.0 + TANH_EPS, 1.0 - TANH_EPS)
            actions = jnp.arctanh(y)
            correction = (np.log(half) + jnp.log1p(-y * y)).sum(-1)
        z = (actions - mean) * jnp.exp(-log_std)
        return (-0.5 * z * z - log_std - 0.5 * np.log(2 * np.pi)).sum(-1) - correction

    def entropy(self, outputs: jax.Array) -> jax.Array:
        """The Gaussian's entropy (tanh: before the squash)."""
        log_std = self.split(outputs)[1]
        return (log_std + 0.5 * (1.0 + np.log(2 * np.pi))).sum(-1)

    def log_prob_and_entropy(
        self, outputs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        return self.log_prob(outputs, actions), self.entropy(outputs)

    def log_prob_and_entropy_fn(
        self, net: Any, batch_apply: Callable[[Any], Apply] = networks.batch_apply
    ) -> Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]:
        """`fn(variables, obs, actions) -> (log_prob, entropy)` at every step of a batch."""
        forward = batch_apply(net)
        return lambda variables, obs, actions: self.log_prob_and_entropy(
            forward(variables, obs), actions
        )

    def clip_numpy(self, actions: np.ndarray) -> np.ndarray:
        return np.clip(actions, self.low, self.high).astype(np.float32)

    def probabilities_numpy(self, outputs: np.ndarray) -> np.ndarray:
        raise EvoacError("a Gaussian policy has densities, not action probabilities")

    def numpy_action(
        self, outputs: np.ndarray, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """The mean action, or with `rng` a draw, clipped to the bounds: a float32 array
        `[dims]` (`[n, dims]` for a batch)."""
        mean, log_std = self.split(np.asarray(outputs, np.float64))
        if rng is not None:
            mean = mean + np.exp(log_std) * rng.standard_normal(mean.shape)
        if self.squash == "tanh":
            center, half = self._box()
            mean = center + half * np.tanh(mean)
        return self.clip_numpy(mean)


SDE_EPS = 1e-6
"""Added to gSDE's variance before the square root, as SB3's `StateDependentNoiseDistribution`."""


@dataclass(frozen=True)
class StateDependentGaussian(DiagonalGaussian):
    """gSDE, generalized state-dependent exploration (Raffin et al. 2021), as SB3's
    `StateDependentNoiseDistribution` with its defaults (full std, no expln, features not
    learnt through the noise).

    The actor (`networks.MLP` with `sde`) outputs the means, its last hidden layer's
    activations `z` (`latent_dim` of them, no gradient) and a log-std matrix `[latent, dims]`.
    An action is `mean + z @ E` with `E = exp(log_std) * eps`, `eps` standard normal `[latent,
    dims]` held for `resample_every` steps of a rollout (`draw_noise`, `sample_with_noise`);
    so `pi(a|s)` is a normal per dimension with variance `z**2 @ exp(log_std)**2`, whose
    log-density and entropy the update uses. `sample` draws a fresh matrix each call.
    """

    latent_dim: int = 0
    resample_every: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.squash != "clip":
            raise EvoacError("use_sde supports action_squash=clip only (SB3's gSDE default)")

    @property
    def actor_options(self) -> dict[str, Any]:
        return {"log_std_init": self.log_std_init, "sde": True}

    def split_sde(self, outputs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """`(mean [..., dims], latent [..., latent], log_std [..., latent, dims])`."""
        dims, latent = self.out_dim, self.latent_dim
        log_std = outputs[..., dims + latent :].reshape(*outputs.shape[:-1], latent, dims)
        return outputs[..., :dims], outputs[..., dims : dims + latent], log_std

    def split(self, outputs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """`(mean, log of the action's std)`: the normal `pi(.|s)` is, per dimension."""
        mean, latent, log_std = self.split_sde(outputs)
        variance = ((latent * latent)[..., :, None] * jnp.exp(2.0 * log_std)).sum(-2)
        return mean, 0.5 * jnp.log(variance + SDE_EPS)

    def draw_noise(self, key: jax.Array, batch: int) -> jax.Array:
        return jax.random.normal(key, (batch, self.latent_dim, self.out_dim))

    def sample_with_noise(self, key: jax.Array, outputs: jax.Array, noise: Any) -> jax.Array:
        mean, latent, log_std = self.split_sde(outputs)
        return mean + (latent[..., :, None] * jnp.exp(log_std) * noise).sum(-2)

    def sample(self, key: jax.Array, outputs: jax.Array) -> jax.Array:
        eps = jax.random.normal(key, (*outputs.shape[:-1], self.latent_dim, self.out_dim))
        return self.sample_with_noise(key, outputs, eps)

    def log_prob_and_entropy_fn(
        self, net: Any, batch_apply: Callable[[Any], Apply] = networks.batch_apply
    ) -> Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]:
        return lambda variables, obs, actions: self.log_prob_and_entropy(
            net.apply(variables, obs), actions
        )

    def numpy_action(
        self, outputs: np.ndarray, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        mean, log_std = (np.asarray(x, np.float64) for x in self.split(jnp.asarray(outputs)))
        if rng is not None:
            mean = mean + np.exp(log_std) * rng.standard_normal(mean.shape)
        return self.clip_numpy(mean)


def for_action_space(space: Any, settings: Any = None) -> Categorical | DiagonalGaussian:
    """The distribution of an env's action space (a gymnax space).

    `settings` (an algorithm config with `ActionSettings`) sets a Gaussian's `log_std_init`;
    a discrete space refuses such a field set away from its default (one-line `EvoacError`).
    """
    if is_continuous(space):
        low, high = box_bounds(space)
        log_std_init = getattr(settings, "log_std_init", LOG_STD_INIT)
        squash = getattr(settings, "action_squash", "clip")
        if getattr(settings, "use_sde", False):
            hidden = getattr(settings, "actor_hidden", ())
            if not hidden:
                raise EvoacError("use_sde needs an actor with a hidden layer (its latent)")
            every = max(0, settings.sde_sample_freq)
            return StateDependentGaussian(low, high, log_std_init, squash, hidden[-1], every)
        return DiagonalGaussian(low, high, log_std_init, squash)
    if hasattr(space, "n"):
        for name in CONTINUOUS_ONLY:
            default = ActionSettings.__dataclass_fields__[name].default
            value = getattr(settings, name, default)
            if value != default:
                raise FieldError(
                    type(settings), name, value,
                    "applies only to continuous action spaces; this env's actions are "
                    f"discrete (leave {{{name}}} at its default {default})",
                )  # fmt: skip
        return Categorical(int(space.n))
    raise EvoacError(f"action space {space!r} is not supported: only discrete and box actions")


def for_env(env: Any, env_params: Any, settings: Any = None) -> Categorical | DiagonalGaussian:
    """`for_action_space` of `env`'s action space."""
    return for_action_space(env.action_space(env_params), settings)


def act(
    actor: networks.MLP, params: Any, obs: jax.Array, key: jax.Array, greedy: bool
) -> jax.Array:
    """The action of a categorical `actor` at `obs` (algorithms act through their
    `distribution.act`; this is the categorical shortcut for scripts and benchmarks)."""
    return Categorical(actor.out_dim).act(actor, params, obs, key, greedy)


def evaluation_action(
    net: networks.MLP, variables: Any, obs: jax.Array, key: jax.Array, greedy: bool
) -> jax.Array:
    """`act` through `networks.forward` (multiply-adds): one policy's action over many
    episodes."""
    return Categorical(net.out_dim).act(net, variables, obs, key, greedy, networks.forward)
