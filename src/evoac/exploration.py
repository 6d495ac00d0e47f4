"""Exploration for sparse rewards: running observation normalisation and novelty search.

Two mechanisms, each an option of `es`, `vanilla-ea2c` and `ea2c` (off by default):

- **Observation normalisation** (`obs_norm`): the actor (and the critic) see
  `clip((obs - mean) / sqrt(var + eps))` with the running mean and variance of every
  observation the algorithm trained on. The statistics are a non-trainable collection,
  `"obs_norm"`, of the networks' variables (as BatchNorm's `batch_stats` are): they are saved
  in `policy_params.msgpack` with the actor, so evaluation, `load_policy` and `evoac eval`
  apply exactly the normalisation training ended with. ES never perturbs them and A2C's
  gradients never reach them (`stop_gradient`). Whoever collects experience updates them:
  the ES from its candidates' episodes, A2C from its batches.
- **Novelty search** (`novelty_weight > 0`; NSR-ES, Conti et al. 2018): the fitness an ES
  strategy (or E-A2C's selection) sees is
  `(1 - w) * rank(return) + w * rank(novelty)` in tie-aware centred ranks, where the novelty of
  an episode is the mean distance of its behaviour descriptor to its `k` nearest neighbours in
  a fixed-size archive (a ring buffer in the algorithm state; every evaluated descriptor is
  inserted). The default descriptor is generic: the episode's final observation, each
  dimension scaled by the archive's spread. When every return is the same (the sparse-reward
  plateau: all episodes time out), only novelty orders the candidates.

Everything here is a pure function of small pytrees: jittable and vmappable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from evoac.config import option
from evoac.envs import PolicyFn, rollout

EXPLORE_NOVELTY_MEAN = "explore/novelty_mean"
"""Metric: mean novelty of the iteration's behaviour descriptors (novelty search on); one of
`evoac.algorithms.algorithm`'s metric names."""

OBS_NORM = "obs_norm"
"""Name of the variable collection that holds the running observation statistics."""

ObsStats = dict[str, jax.Array]
"""`{"count": [], "mean": [obs_dim], "var": [obs_dim]}`: running moments of observations."""


# ---- settings ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObsNormSettings:
    obs_norm: bool = option(False, "normalise observations by their running mean and std")
    obs_norm_clip: float = option(
        10.0, "obs_norm: clip normalised observations to +-this", low=0.0, low_open=True
    )


@dataclass(frozen=True)
class RewardNormSettings:
    """Reward normalisation of the rollout learners (ppo, a2c's nstep mode)."""

    norm_reward: bool = option(
        False,
        "scale the update's rewards by the running std of each env's discounted return "
        "(VecNormalize's norm_reward); returns reported stay raw",
    )
    reward_clip: float = option(
        0.0, "norm_reward: clip scaled rewards to +-this (VecNormalize: 10; 0: none)", low=0.0
    )


@dataclass(frozen=True)
class NoveltySettings:
    novelty_weight: float = option(
        0.0, "novelty search: weight of the novelty rank in the fitness (0: off)", low=0.0, high=1.0
    )
    novelty_k: int = option(10, "novelty: nearest neighbours averaged", low=1)
    novelty_archive: int = option(
        1000, "novelty: archive size (ring buffer of behaviour descriptors)", low=1
    )


@dataclass(frozen=True)
class ExplorationSettings(NoveltySettings, ObsNormSettings):
    """Every exploration option; `ESSettings` includes these fields, `EA2CConfig` the novelty ones
    (its observation normalisation is its learner's)."""


# ---- running observation statistics -------------------------------------------------------


def obs_stats_init(obs_dim: int) -> ObsStats:
    """No data yet: the identity normalisation (mean 0, variance 1)."""
    return {
        "count": jnp.zeros((), jnp.float32),
        "mean": jnp.zeros((obs_dim,), jnp.float32),
        "var": jnp.ones((obs_dim,), jnp.float32),
    }


class Moments(NamedTuple):
    """Count, mean and sum of squared deviations (M2) of a batch of observations."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def batch_moments(obs: jax.Array, mask: jax.Array) -> Moments:
    """Moments of the rows of `obs` `[..., obs_dim]` where `mask` `[...]` is True."""
    obs = obs.reshape(-1, obs.shape[-1])
    weight = mask.reshape(-1).astype(jnp.float32)
    count = weight.sum()
    mean = (obs * weight[:, None]).sum(0) / jnp.maximum(count, 1.0)
    m2 = (((obs - mean) ** 2) * weight[:, None]).sum(0)
    return Moments(count, mean, m2)


def combine_moments(a: Moments, b: Moments) -> Moments:
    """Moments of the union of two batches (Chan et al.'s parallel update)."""
    count = a.count + b.count
    delta = b.mean - a.mean
    share = b.count / jnp.maximum(count, 1.0)
    return Moments(count, a.mean + delta * share, a.m2 + b.m2 + delta**2 * a.count * share)


def reduce_moments(moments: Moments) -> Moments:
    """Combine a stack of moments (leading axes) into one, e.g. one per episode."""
    count = moments.count.reshape(-1)
    mean = moments.mean.reshape(count.shape[0], -1)
    m2 = moments.m2.reshape(count.shape[0], -1)
    total = count.sum()
    weight = count / jnp.maximum(total, 1.0)
    grand = (mean * weight[:, None]).sum(0)
    m2 = m2.sum(0) + (count[:, None] * (mean - grand) ** 2).sum(0)
    return Moments(total, grand, m2)


def update_obs_stats(stats: ObsStats, moments: Moments) -> ObsStats:
    """Fold a batch's moments into the running statistics; an empty batch changes nothing."""
    old = Moments(stats["count"], stats["mean"], stats["var"] * stats["count"])
    new = combine_moments(old, moments)
    var = jnp.where(new.count > 0, new.m2 / jnp.maximum(new.count, 1.0), stats["var"])
    return {"count": new.count, "mean": new.mean, "var": var}


def normalize(stats: ObsStats, obs: jax.Array, clip: float) -> jax.Array:
    """`clip((obs - mean) / sqrt(var + 1e-8), -clip, clip)`."""
    scaled = (obs - stats["mean"]) * jax.lax.rsqrt(stats["var"] + 1e-8)
    return jnp.clip(scaled, -clip, clip)


def get_obs_stats(variables: Any) -> ObsStats | None:
    """The statistics held in a network's variables, or None if it does not normalise."""
    return variables.get(OBS_NORM) if isinstance(variables, dict) else None


def set_obs_stats(variables: Any, stats: ObsStats | None) -> Any:
    """`variables` with their statistics replaced (unchanged if `stats` is None)."""
    if stats is None:
        return variables
    return {**variables, OBS_NORM: stats}


def trainable(variables: Any) -> Any:
    """The variables without the statistics: what ES perturbs and A2C differentiates."""
    if isinstance(variables, dict) and OBS_NORM in variables:
        return {k: v for k, v in variables.items() if k != OBS_NORM}
    return variables


# ---- novelty search -------------------------------------------------------------------------


class NoveltyArchive(struct.PyTreeNode):
    """A ring buffer of behaviour descriptors; `count` is how many were ever inserted."""

    entries: jax.Array  # [size, descriptor_dim]
    count: jax.Array  # int32

    @property
    def size(self) -> int:
        return self.entries.shape[0]

    @property
    def valid(self) -> jax.Array:
        return jnp.arange(self.size) < self.count


def archive_init(size: int, descriptor_dim: int) -> NoveltyArchive:
    return NoveltyArchive(jnp.zeros((size, descriptor_dim), jnp.float32), jnp.int32(0))


def archive_insert(archive: NoveltyArchive, descriptors: jax.Array) -> NoveltyArchive:
    """Write `descriptors` `[n, dim]` after the last one, overwriting the oldest when full.

    With more descriptors than slots, only the last `size` are kept.
    """
    n, size = descriptors.shape[0], archive.size
    if n > size:
        descriptors = descriptors[n - size :]
        skipped, n = n - size, size
    else:
        skipped = 0
    slots = (archive.count + skipped + jnp.arange(n)) % size
    return NoveltyArchive(archive.entries.at[slots].set(descriptors), archive.count + skipped + n)


def novelty(archive: NoveltyArchive, descriptors: jax.Array, k: int) -> jax.Array:
    """Mean distance of each descriptor `[n, dim]` to its `k` nearest archive entries `[n]`.

    Each dimension is divided by its standard deviation over the archive (so a generic
    descriptor such as the raw observation is not dominated by its widest dimension; a
    dimension with no spread is left as it is). Fewer than `k` entries: the mean over those
    there are; an empty archive: zeros.
    """
    valid = archive.valid
    filled = jnp.minimum(archive.count, archive.size).astype(jnp.float32)
    w = valid.astype(jnp.float32)[:, None]
    mean = (archive.entries * w).sum(0) / jnp.maximum(filled, 1.0)
    std = jnp.sqrt((((archive.entries - mean) ** 2) * w).sum(0) / jnp.maximum(filled, 1.0))
    scale = jnp.where(std > 1e-8, std, 1.0)
    diff = (descriptors[:, None, :] - archive.entries[None, :, :]) / scale
    dist = jnp.sqrt((diff**2).sum(-1))  # [n, size]
    dist = jnp.where(valid[None, :], dist, jnp.inf)
    k = min(k, archive.size)
    nearest = -jax.lax.top_k(-dist, k)[0]  # [n, k], ascending
    used = jnp.arange(k) < filled
    total = jnp.where(used[None, :], nearest, 0.0).sum(-1)
    return total / jnp.maximum(jnp.minimum(filled, k), 1.0)


def tied_centered_ranks(x: jax.Array) -> jax.Array:
    """Centred ranks in [-0.5, 0.5]; tied values share their average rank."""
    less = (x[None, :] < x[:, None]).sum(1)
    equal = (x[None, :] == x[:, None]).sum(1)
    ranks = (less + (equal - 1) / 2).astype(jnp.float32)
    return ranks / jnp.maximum(x.shape[0] - 1, 1) - 0.5


def mix_fitness(returns: jax.Array, novelties: jax.Array, weight: float) -> jax.Array:
    """NSR-ES fitness: `(1 - weight) * rank(returns) + weight * rank(novelties)`."""
    return (1.0 - weight) * tied_centered_ranks(returns) + weight * tied_centered_ranks(novelties)


def novelty_fitness(
    archive: NoveltyArchive, returns: jax.Array, descriptors: jax.Array, weight: float, k: int
) -> tuple[jax.Array, NoveltyArchive, jax.Array]:
    """`(fitness, archive with descriptors inserted, novelties)` for one generation.

    Novelty is measured against the archive as it was before this generation.
    """
    novelties = novelty(archive, descriptors, k)
    fitness = mix_fitness(returns, novelties, weight)
    return fitness, archive_insert(archive, descriptors), novelties


# ---- episodes that report what exploration needs ----------------------------------------


class EpisodeSummary(NamedTuple):
    """Per episode: return, length, behaviour descriptor and observation moments."""

    returns: jax.Array  # [n]
    lengths: jax.Array  # [n]
    final_obs: jax.Array  # [n, obs_dim]: the observation the episode ended in
    moments: Moments  # per episode: [n], [n, obs_dim], [n, obs_dim]


def episode_summaries(
    env: Any, env_params: Any, policy: PolicyFn, key: jax.Array, horizon: int, num_episodes: int
) -> EpisodeSummary:
    """Run `num_episodes` episodes like `envs.episode_returns` (same keys, same episodes).

    Besides returns and lengths, each episode reports its final observation (the default
    behaviour descriptor) and the moments of the observations the policy acted on.
    """

    def one(k):
        traj = rollout(env, env_params, policy, k, horizon)
        final = final_observations(traj.next_obs, traj.valid)
        return traj.episode_return, traj.length, final, batch_moments(traj.obs, traj.valid)

    ret, length, final, moments = jax.vmap(one)(jax.random.split(key, num_episodes))
    return EpisodeSummary(ret, length, final, moments)


def final_observations(next_obs: jax.Array, valid: jax.Array) -> jax.Array:
    """The observation each padded episode `[..., T, obs_dim]` ended in: `[..., obs_dim]`."""
    last = jnp.maximum(valid.sum(-1) - 1, 0)
    return jnp.take_along_axis(next_obs, last[..., None, None], axis=-2)[..., 0, :]


# ---- the novelty part of an algorithm ------------------------------------------------------


@dataclass(frozen=True)
class NoveltySearch:
    """Static novelty settings of one algorithm; its archive lives in the algorithm's state."""

    weight: float = 0.0
    k: int = 10
    archive_size: int = 1000

    @classmethod
    def from_settings(cls, settings: Any) -> NoveltySearch:
        return cls(settings.novelty_weight, settings.novelty_k, settings.novelty_archive)

    @property
    def enabled(self) -> bool:
        return self.weight > 0

    def init(self, descriptor_dim: int) -> NoveltyArchive | None:
        """An empty archive, or None when novelty is off (then the state has no extra leaves)."""
        return archive_init(self.archive_size, descriptor_dim) if self.enabled else None

    def fitness(
        self, archive: NoveltyArchive | None, returns: jax.Array, descriptors: jax.Array
    ) -> tuple[jax.Array, NoveltyArchive | None, dict]:
        """`(fitness, archive, metrics)`: the returns themselves when novelty is off."""
        if not self.enabled:
            return returns, archive, {}
        fitness, archive, novelties = novelty_fitness(
            archive, returns, descriptors, self.weight, self.k
        )
        return fitness, archive, {EXPLORE_NOVELTY_MEAN: novelties.mean()}
