"""Trained policies as plain callables: a numpy observation in, an action out (an int for a
discrete action space, a float32 array inside the bounds for a continuous one).

    policy = evoac.load_policy("runs/a2c-CartPole-v0", seed=3)
    env = gymnasium.make("CartPole-v0")
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(policy(obs))

The actor is rebuilt from the run's `config.json` (through the algorithm registry, so every
algorithm's actor comes back the same way) and its parameters from `policy_params.msgpack`,
where they are stacked over seeds.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from evoac.algorithms.registry import get_entry
from evoac.distributions import Categorical, Distribution
from evoac.envs import EnvSpec, env_dims, make_env
from evoac.errors import EvoacError
from evoac.runner import RunConfig, read_run_config
from evoac.runner.plan import describe_seeds

PARAMS_FILE = "policy_params.msgpack"


@dataclass(frozen=True)
class TrainedRun:
    """A finished run directory: settings, rebuilt algorithm and the seeds' final actors."""

    path: Path | None
    """Its directory; None for a run kept in memory (`evoac.train(..., out=None)`)."""
    run: RunConfig
    algo_config: Any
    algorithm: Any
    spec: EnvSpec
    obs_dim: int
    num_actions: int
    """Discrete actions, or the size of a continuous action box (`envs.env_dims`)."""
    params: Any
    """Actor parameters of every seed, stacked on a leading seed axis."""
    summary: dict | None

    @property
    def seeds(self) -> list[int]:
        return self.run.seeds

    def seed_index(self, seed: int | None) -> int:
        if seed is None:
            return 0
        if seed not in self.seeds:
            where = "" if self.path is None else f" {str(self.path)!r}"
            raise EvoacError(
                f"seed {seed} is not in the run{where}; "
                f"expected one of {describe_seeds(self.seeds)}"
            )
        return self.seeds.index(seed)

    def params_of(self, seed: int | None) -> Any:
        i = self.seed_index(seed)
        return jax.tree.map(lambda x: x[i], self.params)

    @functools.cached_property
    def _apply(self) -> Any:
        return jax.jit(self.algorithm.actor.apply)

    def policy(
        self,
        seed: int | None = None,
        *,
        stochastic: bool = False,
        rng: np.random.Generator | int | Sequence[int] | None = None,
    ) -> Policy:
        """The final policy of `seed` (default: the first) as a numpy callable."""
        index = self.seed_index(seed)
        return Policy(
            self._apply,
            self.params_of(self.seeds[index]),
            self.obs_dim,
            self.num_actions,
            stochastic=stochastic,
            rng=rng,
            env_id=self.run.env_id,
            seed=self.seeds[index],
            algo=self.run.algo,
            distribution=self.algorithm.distribution,
        )

    def status_of(self, seed: int) -> str | None:
        if self.summary is None:
            return None
        for row in self.summary.get("per_seed", []):
            if row.get("seed") == seed:
                return row.get("status")
        return None


def load_run(run_dir: str | Path) -> TrainedRun:
    """Read a finished run directory; one-line `EvoacError`s for missing or corrupt files."""
    path = Path(run_dir)
    _, run, algo_config = read_run_config(path, label="run directory")
    where = f"run directory {str(path)!r}"
    params_path = path / PARAMS_FILE
    if not params_path.exists():
        raise EvoacError(
            f"{where} has no {PARAMS_FILE}: the run has not finished; "
            f"continue it with `evoac train --resume {path}`"
        )
    summary = None
    if (path / "summary.json").exists():
        try:
            summary = json.loads((path / "summary.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            summary = None
    return trained_run(run, algo_config, params_path.read_bytes(), summary, path)


def trained_run(
    run: RunConfig,
    algo_config: Any,
    params_bytes: bytes,
    summary: dict | None = None,
    path: Path | None = None,
) -> TrainedRun:
    """A run's final actors from its settings and the contents of its policy_params.msgpack
    (`path`: its directory, None for a run kept in memory)."""
    where = "the run" if path is None else f"run directory {str(path)!r}"
    env, env_params, spec = make_env(run.env_id, run.vector_mode)
    algorithm = get_entry(run.algo).build(algo_config, env, env_params, spec.horizon)
    obs_dim, num_actions = env_dims(env, env_params)
    template = jax.eval_shape(algorithm.actor.init, jax.random.PRNGKey(0), jnp.zeros((obs_dim,)))
    try:
        restored = serialization.msgpack_restore(params_bytes)
    except Exception as err:  # msgpack raises several unrelated types on bad input
        raise EvoacError(f"{where}: {PARAMS_FILE} is corrupt ({type(err).__name__})") from None
    expected = jax.tree.structure(template)
    if not isinstance(restored, dict) or jax.tree.structure(restored) != expected:
        raise EvoacError(f"{where}: {PARAMS_FILE} does not match the actor in config.json")
    for leaf, spec_leaf in zip(jax.tree.leaves(restored), jax.tree.leaves(template), strict=True):
        if not isinstance(leaf, np.ndarray) or leaf.shape != (run.num_seeds, *spec_leaf.shape):
            raise EvoacError(f"{where}: {PARAMS_FILE} does not match the actor in config.json")
    return TrainedRun(
        path, run, algo_config, algorithm, spec, obs_dim, num_actions, restored, summary
    )


class Policy:
    """The final actor of one seed: call it on one observation (-> int) or a batch (-> ints);
    for a continuous action space, float32 arrays `[dims]` (`[n, dims]`), clipped to the box.

    Greedy (the most likely action, a Gaussian's mean) by default; with `stochastic=True` it
    samples from the action distribution (`distribution`, default categorical) using `rng` (a
    `numpy.random.Generator` or a seed).
    """

    def __init__(
        self,
        apply: Any,
        params: Any,
        obs_dim: int,
        num_actions: int,
        *,
        stochastic: bool = False,
        rng: np.random.Generator | int | Sequence[int] | None = None,
        env_id: str = "",
        seed: int = 0,
        algo: str = "",
        distribution: Distribution | None = None,
    ):
        self.params = params
        self.obs_dim, self.num_actions = obs_dim, num_actions
        self.stochastic = stochastic
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.env_id, self.seed, self.algo = env_id, seed, algo
        self._logits = apply  # (params, obs) -> logits, jitted
        self.distribution = Categorical(num_actions) if distribution is None else distribution

    def logits(self, obs: Any) -> np.ndarray:
        """Action logits for one observation `[obs_dim]` or a batch `[n, obs_dim]`."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1:] != (self.obs_dim,) or obs.ndim > 2:
            raise ValueError(
                f"observation of shape {obs.shape}; expected ({self.obs_dim},) or "
                f"(n, {self.obs_dim}) for {self.env_id}"
            )
        return np.asarray(self._logits(self.params, obs))

    def probabilities(self, obs: Any) -> np.ndarray:
        return self.distribution.probabilities_numpy(self.logits(obs))

    def __call__(self, obs: Any) -> int | np.ndarray:
        rng = self.rng if self.stochastic else None
        return self.distribution.numpy_action(self.logits(obs), rng)

    def __repr__(self) -> str:
        mode = "stochastic" if self.stochastic else "greedy"
        return f"Policy({self.algo} on {self.env_id}, seed {self.seed}, {mode})"


def load_policy(
    run_dir: str | Path,
    seed: int | None = None,
    *,
    stochastic: bool = False,
    rng: np.random.Generator | int | Sequence[int] | None = None,
) -> Policy:
    """The final policy of `seed` (default: the run's first seed) of a finished run.

    Returns a callable mapping one numpy observation to an int action (a batch to an int
    array; continuous actions: float32 arrays inside the bounds); no JAX knowledge is needed
    to use it, e.g. in a plain Gymnasium loop. `rng` seeds the sampling of `stochastic=True`.
    """
    return load_run(run_dir).policy(seed, stochastic=stochastic, rng=rng)
