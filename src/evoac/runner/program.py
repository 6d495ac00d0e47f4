"""The pure, compiled part of a run: one seed's carry, its iterations, blocks and evaluations,
and the chunk that runs them for every seed (see the package's docstring for its structure).

Nothing here does I/O or keeps state between calls; `Trainer` (`compile.py`) builds a
`Program` for a run's plan and compiles its chunk.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.extend.core import jaxpr_as_fun
from jax.sharding import PartitionSpec as P

from evoac import networks
from evoac.algorithms.algorithm import (
    TRAIN_EPISODES,
    TRAIN_RETURN_MAX,
    TRAIN_RETURN_MEAN,
    TRAIN_STEPS,
    source_return_max,
)
from evoac.envs import EnvSpec, episode_returns
from evoac.runner.plan import Plan, RunConfig


class SeedCarry(struct.PyTreeNode):
    """Everything that changes during training, for one seed."""

    algo_state: Any
    train_key: jax.Array
    eval_key: jax.Array
    iteration: jax.Array  # iterations done
    train_episodes: jax.Array
    train_steps: jax.Array
    eval_episodes: jax.Array
    hit: jax.Array  # a training episode reached the first-hit threshold
    solved: jax.Array
    diverged: jax.Array
    diverged_iteration: jax.Array  # numbered as in curves.csv (from 1); -1 if not diverged


def reported_metrics(metrics: dict) -> dict:
    """The scalar metrics an algorithm reports for people (`losses/...`, `es/...`): all but
    the `train/...` ones, which the iteration records hold under their own names."""
    return {k: v for k, v in metrics.items() if not k.startswith("train/") and jnp.ndim(v) == 0}


def _all_finite(tree: Any) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


class Program:
    """The compiled program of one run: `algorithm.step` in iterations, blocks and chunks over
    the seeds of `plan`, with the evaluations between blocks.

    `chunk_fn(carries, first_block, *lane_args)` is the jitted chunk (donating the carries):
    `chunk_blocks` blocks of every seed, returning the new carries and the blocks' records,
    leading axes `[block, seed]` (`[block, seed, iteration]` for the iteration records).

    `lane_values` holds, per seed, the values of the config fields that differ between the
    trials of a batch (`runner.batched`), arrays with a leading axis [seed]; one trial has
    none (`lane_args` is then empty) and builds its algorithm once.
    """

    def __init__(
        self,
        run: RunConfig,
        env: Any,
        env_params: Any,
        spec: EnvSpec,
        algorithm: Any,
        plan: Plan,
        lane_values: dict[str, Any] | None = None,
    ):
        self.run = run
        self.env, self.env_params, self.spec = env, env_params, spec
        self.algorithm = algorithm
        self.plan = plan
        self.lane_values = lane_values or {}
        self.lane_args = (self.lane_values,) if self.lane_values else ()
        chunk = self._chunk
        if plan.num_devices > 1:
            # Each device runs the whole chunk on its own seeds: no communication, and a
            # device whose seeds have all stopped skips its blocks.
            chunk = jax.shard_map(
                chunk,
                mesh=plan.mesh,
                in_specs=(P("seeds"), P(), *[P("seeds")] * len(self.lane_args)),
                out_specs=(P("seeds"), P(None, "seeds")),
                check_vma=False,
            )
        self.chunk_fn = jax.jit(chunk, donate_argnums=0)

    def algorithm_for(self, lane_values: dict) -> Any:
        """The algorithm one seed trains: this program's own, as one trial has no lane values
        (a batch builds its lane's, `runner.batched.BatchedTrainer`)."""
        return self.algorithm

    def init_carry(self, seed: jax.Array, lane_values: dict | None = None) -> SeedCarry:
        init_key, train_key, eval_key = jax.random.split(jax.random.PRNGKey(seed), 3)
        zero = jnp.int32(0)
        return SeedCarry(
            algo_state=self.algorithm_for(lane_values or {}).init(init_key),
            train_key=train_key,
            eval_key=eval_key,
            iteration=zero,
            train_episodes=zero,
            train_steps=zero,
            eval_episodes=zero,
            hit=jnp.bool_(False),
            solved=jnp.bool_(False),
            diverged=jnp.bool_(False),
            diverged_iteration=jnp.int32(-1),
        )

    def _training(self, carry: SeedCarry) -> jax.Array:
        """Whether a seed runs its next iteration: not stopped early, and within its budgets
        (the iterations of the episode budget; the step budget not yet reached, so the
        iteration that reaches it is its last and may pass it)."""
        stopped = carry.diverged | (carry.solved & carry.hit & self.run.early_stop)
        training = ~stopped & (carry.iteration < self.plan.total_iterations)
        if self.run.max_steps:  # no step budget: the program of a run before step budgets
            training = training & (carry.train_steps < self.run.max_steps)
        return training

    def training_on_host(self, carries: SeedCarry) -> np.ndarray:
        """Which seeds still train, computed on the host from the few flags it needs (an
        eager `vmap` would compile a handful of small programs in every run)."""
        flags = ("diverged", "solved", "hit", "iteration", "train_steps")
        host = {flag: np.asarray(getattr(carries, flag)) for flag in flags}
        return self._training(carries.replace(**host))

    def _iteration(self, algorithm: Any, carry: SeedCarry, _) -> tuple[SeedCarry, dict]:
        key = jax.random.fold_in(carry.train_key, carry.iteration)
        new_state, metrics = algorithm.step(carry.algo_state, key)
        active = self._training(carry)
        # Policy parameters and losses; other state (e.g. a parent fitness of -inf) may be infinite.
        finite = _all_finite(algorithm.policy_params(new_state)) & _all_finite(metrics)
        keep = active & finite
        algo_state = jax.tree.map(
            lambda new, old: jnp.where(keep, new, old), new_state, carry.algo_state
        )
        diverging = active & ~finite
        episodes = jnp.where(active, metrics[TRAIN_EPISODES], 0)
        steps = jnp.where(active, metrics[TRAIN_STEPS], 0)
        hit_sources = sum(  # bit i: a training episode of kind `episode_sources[i]` hit
            (self._source_max(metrics, source) >= self.spec.threshold).astype(jnp.int32) << i
            for i, source in enumerate(self.plan.episode_sources)
        )
        carry = carry.replace(
            algo_state=algo_state,
            iteration=carry.iteration + active,
            train_episodes=carry.train_episodes + episodes,
            train_steps=carry.train_steps + steps,
            hit=carry.hit | (active & (metrics[TRAIN_RETURN_MAX] >= self.spec.threshold)),
            diverged=carry.diverged | diverging,
            diverged_iteration=jnp.where(diverging, carry.iteration + 1, carry.diverged_iteration),
        )
        record = {
            "active": active,
            "iteration": carry.iteration,
            "train_episodes": carry.train_episodes,
            "train_steps": carry.train_steps,
            "return_mean": metrics[TRAIN_RETURN_MEAN],
            "return_max": metrics[TRAIN_RETURN_MAX],
            "iteration_episodes": episodes,
            "iteration_steps": steps,
            "hit_sources": jnp.where(active, hit_sources, 0),
            **reported_metrics(metrics),  # for the loggers (`runner.loggers`), not the history
        }
        return carry, record

    def _source_max(self, metrics: dict, source: str) -> jax.Array:
        """The best return of this iteration's training episodes of kind `source`."""
        if len(self.plan.episode_sources) == 1:
            return metrics[TRAIN_RETURN_MAX]
        return metrics[source_return_max(source)]

    def evaluate(self, actor_params: Any, key: jax.Array, episodes: int | None = None) -> jax.Array:
        """Mean return of the current policy over `episodes` (default `eval_episodes`)."""
        actor, distribution = self.algorithm.actor, self.algorithm.distribution
        greedy = self.run.eval_greedy

        def policy(obs, k):  # one policy, many episodes: multiply-adds (`networks.forward`)
            return distribution.act(actor, actor_params, obs, k, greedy, networks.forward)

        returns, _ = episode_returns(
            self.env, self.env_params, policy, key, self.spec.horizon,
            episodes or self.run.eval_episodes,
        )  # fmt: skip
        return returns.mean()

    def _train_block(self, carry: SeedCarry, lane_values: dict) -> tuple[SeedCarry, dict]:
        """The block's training iterations; `evaluated` marks the seeds its evaluation scores."""
        was_training = self._training(carry)
        iteration = functools.partial(self._iteration, self.algorithm_for(lane_values))
        carry, records = jax.lax.scan(iteration, carry, None, self.plan.iterations_per_block)
        return carry, {"iterations": records, "evaluated": was_training & ~carry.diverged}

    def _eval_block(
        self, policy_params: Any, eval_keys: jax.Array, evaluated: jax.Array, block: jax.Array
    ) -> dict:
        """Evaluate a group of seeds' policies after a block (and confirm a pass, where
        asked); leading axis [seed] everywhere."""
        confirm_episodes = self.plan.confirm_episodes
        eval_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, block)
        eval_return = jax.vmap(self.evaluate)(policy_params, eval_keys)
        eval_return = jnp.where(evaluated, eval_return, jnp.nan)
        passed = evaluated & (eval_return >= self.spec.solve_score)
        eval_episodes = evaluated * self.run.eval_episodes
        confirm_return = jnp.full_like(eval_return, jnp.nan)
        if confirm_episodes:
            # Run only when a seed of the group passed (most evaluations fail); used and
            # charged only where one did. Its start states are not the evaluation's.
            def confirm() -> jax.Array:
                keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, 1)
                evaluate = lambda p, k: self.evaluate(p, k, confirm_episodes)  # noqa: E731
                return jax.vmap(evaluate)(policy_params, keys)

            confirm_return = jax.lax.cond(
                jnp.any(passed), confirm, lambda: jnp.full_like(eval_return, jnp.nan)
            )
            confirm_return = jnp.where(passed, confirm_return, jnp.nan)
            passed = passed & (confirm_return >= self.spec.solve_score)
            eval_episodes += jnp.isfinite(confirm_return) * confirm_episodes
        return {
            "eval_return": eval_return,
            "confirm_return": confirm_return,
            "passed": passed,
            "eval_episodes": eval_episodes,
        }

    def _in_groups(
        self, fn: Any, size: int, carries: Any, active: jax.Array, *args: Any
    ) -> tuple[Any, dict]:
        """`fn(carries, *args)` on groups of `size` seeds, one group after the other.

        A group with no `active` seed is skipped: its carries pass through, its outputs are
        zeros (`evaluated` False, which the host reads as no row).
        """

        def group(carries, active, *args):
            # Traced once (the algorithm's step is most of the compile time): the cond's
            # branch replays the jaxpr, and the skip branch takes its output shapes.
            traced, out_shape = jax.make_jaxpr(fn, return_shape=True)(carries, *args)
            out_tree = jax.tree.structure(out_shape)

            def run(*inputs):
                leaves = jaxpr_as_fun(traced)(*jax.tree.leaves(inputs))
                return jax.tree.unflatten(out_tree, leaves)

            def skip(carries, *_):
                return carries, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape[1])

            return jax.lax.cond(jnp.any(active), run, skip, carries, *args)

        local = active.shape[0]  # this device's seeds
        if size >= local:
            return group(carries, active, *args)
        split = lambda x: x.reshape(local // size, size, *x.shape[1:])  # noqa: E731
        merge = lambda x: x.reshape(local, *x.shape[2:])  # noqa: E731
        out = jax.lax.map(lambda a: group(*a), jax.tree.map(split, (carries, active, *args)))
        return jax.tree.map(merge, out)

    def _chunk(
        self, carries: SeedCarry, first_block: jax.Array, lane_values: dict | None = None
    ) -> tuple[SeedCarry, dict]:
        lane_values = lane_values or {}

        def body(carries, offset):
            block = first_block + offset
            training = jax.vmap(self._training)(carries) & (block < self.plan.total_blocks)
            carries, trained = self._in_groups(
                jax.vmap(self._train_block), self.plan.seed_group, carries, training, lane_values
            )
            evaluated = trained["evaluated"]
            # The groups take only what the evaluation reads (slicing every leaf of the
            # carries into groups and back cost a kernel per leaf and direction).
            policies = jax.vmap(self.algorithm.policy_params)(carries.algo_state)

            def score(_, params, keys, evaluated):  # nothing passes through the groups
                return (), self._eval_block(params, keys, evaluated, block)

            _, scores = self._in_groups(
                score, self.plan.eval_group, (), evaluated, policies, carries.eval_key, evaluated
            )
            carries = carries.replace(
                eval_episodes=carries.eval_episodes + scores.pop("eval_episodes"),
                solved=carries.solved | scores.pop("passed"),
            )
            return carries, trained | scores

        return jax.lax.scan(body, carries, jnp.arange(self.plan.chunk_blocks))
