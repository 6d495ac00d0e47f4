"""Train many seeds as one compiled program; the only module that does I/O.

Structure of the compiled chunk (compiled once per run, reused for every chunk):

    shard_map over devices                      (the seeds split evenly; see `split_devices`)
      scan over eval blocks                     (unbatched: one block index for all seeds)
        map over a device's groups of seeds     (one after the other; see `seed_group_size`)
          vmap over the seeds of a group
            scan over `iterations_per_block` iterations of `algorithm.step`
        map over (wider) groups of seeds
          vmap over the seeds of a group
            evaluate the current policy on `eval_episodes` episodes (and confirm a pass on
            `confirm_episodes` fresh ones, where asked)

A block holds `ceil(eval_every / episodes_per_iteration)` iterations, so evaluation happens
every `eval_every` training episodes or at the next iteration boundary after it. Iteration
`i` of a seed uses the key `fold_in(train_key, i)`, so results do not depend on the chunk size
or on the other seeds in the batch. A seed stops training (and spending episodes) once it is
solved (with `early_stop`), or if it diverges; the run ends when no seed is still training.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct
from jax.extend.core import jaxpr_as_fun
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from evoac import analysis, networks
from evoac.config import from_dict, option, to_dict, validate
from evoac.envs import EnvSpec, EvoacError, episode_returns, make_env
from evoac.registry import build_config, candidate_actions, get_entry, variants
from evoac.runner.history import CURVE_COLUMNS as CURVE_COLUMNS
from evoac.runner.history import ROW_COLUMNS, History, curves_csv, empty_columns


@dataclass(frozen=True)
class RunConfig:
    """Settings of a run that are not hyperparameters of the algorithm."""

    algo: str = option("a2c", "algorithm name")
    env_id: str = option("CartPole-v0", "environment id")
    preset: str = option("paper", "named configuration of the algorithm")
    seed: int = option(0, "first seed; seeds are seed..seed+num_seeds-1", low=0)
    num_seeds: int = option(10, "number of seeds trained at once", low=1)
    max_episodes: int = option(1000, "training-episode budget per seed", low=1)
    eval_every: int = option(50, "training episodes between evaluations", low=1)
    eval_episodes: int = option(100, "episodes per evaluation", low=1)
    eval_greedy: bool = option(True, "evaluate the greedy (argmax) policy")
    early_stop: bool = option(True, "a seed stops training once it is solved and hit")
    chunk_blocks: int = option(0, "eval blocks per compiled chunk (0: about 20 chunks)", low=0)
    confirm_episodes: int = option(
        -1,
        "fresh episodes a passing evaluation must also pass before a seed counts as solved "
        "(0: none; -1: the environment's default, 500 on MountainCar-v0, else 0)",
        low=-1,
    )
    devices: int = option(
        0, "devices the seeds are split over (0: the most, up to all, that divide the seeds)", low=0
    )
    seed_group: int = option(
        0,
        "seeds a device steps side by side, group after group (0: up to 64 parallel "
        "episodes, see `seed_group_size`)",
        low=0,
    )


MAX_SEED = 2**32 - 1  # seeds become uint32 PRNG keys
_COMPILED_CHUNKS: dict[tuple, Any] = {}  # (Trainer class, RunConfig, algo config) -> executable
_COMPILED_CHUNKS_KEPT = 8
_COMPILED_INITS: dict[tuple, Any] = {}  # same keys: the compiled `initial_carries`
_COMPILED_AHEAD_S: dict[tuple, float] = {}  # same keys: seconds `compile_ahead` spent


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


def split_devices(num_seeds: int, requested: int = 0) -> int:
    """How many devices `num_seeds` seeds are split over: each device trains the same number.

    `requested` 0 takes the most devices, up to all of them, that divide the seeds evenly
    (100 seeds on 2 CPU devices: 2 x 50; 7 seeds: 1 x 7). Results depend on this number only
    through floating-point rounding (a batch of 50 compiles to other vector code than one of
    100), so the summary records it and `devices=N` pins it.
    """
    available = len(jax.devices())
    if requested > available:
        raise EvoacError(
            f"devices={requested} but this process has {available}; use 0 (all) or at most "
            f"{available} (more CPU devices: EVOAC_CPU_DEVICES=N before starting Python)"
        )
    if requested:
        if num_seeds % requested:
            raise EvoacError(
                f"devices={requested} does not divide the {num_seeds} seeds; use a divisor or 0"
            )
        return requested
    return max(d for d in range(1, min(available, num_seeds) + 1) if num_seeds % d == 0)


GROUP_EPISODES = 64
"""Parallel training episodes a device steps side by side, by default (see `seed_group_size`)."""
EVAL_GROUP_EPISODES = 500
"""The same for evaluation episodes: rollouts alone, which run best about this wide (es-best at
100 seeds with the default evaluation: 11.0 s steady with groups of 5 seeds' 100 episodes, 11.3 s
with all 50 of a device's seeds together, 13.9 s one seed at a time)."""


def seed_group_size(
    seeds_per_device: int, parallel_episodes: int, requested: int = 0, target: int = GROUP_EPISODES
) -> int:
    """How many of a device's seeds run side by side; the groups run one after the other.

    Wide batches are slow on a CPU: an A2C update over 2,500 learners' padded episodes streams
    tensors of 64 MB (many times the cache) through every layer, and a rollout steps until the
    longest of all its episodes has ended. A small group keeps its tensors in cache and stops
    at its own longest episode: at 100 seeds (50 per device), ea2c trains 1.7x as fast one
    seed (50 learners) at a time as with all 50 seeds side by side; a2c, one episode per
    seed, is fastest with all its seeds together. Queued ES candidates (`ES.lanes`) count as
    no parallel episodes: a queue never waits for its longest episode, so all of a device's
    seeds share one (es and es-best train alike in groups of 10 or 50 seeds, vanilla-ea2c
    10% faster in one group of 50, which also compiles 0.5 s faster: no loop over groups).
    `requested` 0 takes the largest divisor of the device's seeds with at most `target`
    parallel episodes (at least one seed). Training and evaluation are grouped
    apart (`seed_group`, `eval_group` of a `Trainer`). Results depend on the grouping only
    through floating-point rounding.
    """
    if requested:
        if seeds_per_device % requested:
            raise EvoacError(
                f"seed_group={requested} does not divide the {seeds_per_device} seeds of a "
                f"device; use a divisor or 0"
            )
        return requested
    most = max(1, target // max(1, parallel_episodes))
    return max(g for g in range(1, min(most, seeds_per_device) + 1) if seeds_per_device % g == 0)


def _keep(cache: dict, key: tuple | None, value: Any) -> None:
    """Remember `value` under `key` (most recently used last), at most `_COMPILED_CHUNKS_KEPT`."""
    if key is None:
        return
    cache.pop(key, None)
    cache[key] = value
    while len(cache) > _COMPILED_CHUNKS_KEPT:
        cache.pop(next(iter(cache)))


def _all_finite(tree: Any) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


COMPILATION_CACHE_ENV = "EVOAC_COMPILATION_CACHE"


def enable_compilation_cache() -> str | None:
    """Keep compiled programs on disk, so that a later run of the same shapes skips XLA.

    The directory is `$EVOAC_COMPILATION_CACHE`, else `$XDG_CACHE_HOME/evoac/jax` (default
    `~/.cache/evoac/jax`); `EVOAC_COMPILATION_CACHE=0` turns it off, and a directory already
    set in `jax.config` is kept. JAX keys the cache on the program, its compile options and
    the JAX version, so a stale entry is never used. Programs are kept whatever their compile
    time (JAX's default keeps only those over a second, which left out the initialisation,
    0.7 s to compile in every process). Returns the directory in use, if any.
    """
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    setting = os.environ.get(COMPILATION_CACHE_ENV)
    if setting is not None and setting.strip().lower() in ("", "0", "off", "false", "no"):
        return None
    cache_home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = setting or os.path.join(cache_home, "evoac", "jax")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


class Trainer:
    """Builds the algorithm and the compiled chunk for one `RunConfig` + algorithm config."""

    def __init__(self, run: RunConfig, algo_config: Any):
        enable_compilation_cache()  # before the first compilation of this process, if it can
        self.run = validate(run)
        self.algo_config = algo_config
        self.entry = get_entry(run.algo)
        last_seed = run.seed + run.num_seeds - 1
        if last_seed > MAX_SEED:
            raise EvoacError(
                f"seeds {run.seed}..{last_seed} go past {MAX_SEED}; lower --seed or --seeds"
            )
        self.env, self.env_params, self.spec = make_env(run.env_id)
        self.algorithm = self.entry.build(algo_config, self.env, self.env_params, self.spec.horizon)
        per_iteration = self.algorithm.episodes_per_iteration
        if run.max_episodes < per_iteration:
            raise EvoacError(
                f"max_episodes={run.max_episodes} is below one iteration of {run.algo} "
                f"({per_iteration} episodes); use at least {per_iteration}"
            )
        self.episodes_per_iteration = per_iteration
        # The kinds of training episode an iteration runs (first hits are traced to them); with
        # more than one, `step` reports each kind's best return as `train/return_max/KIND`.
        self.episode_sources = tuple(getattr(self.algorithm, "episode_sources", ("training",)))
        self.confirm_episodes = (
            self.spec.confirm_episodes if run.confirm_episodes < 0 else run.confirm_episodes
        )
        self.total_iterations = run.max_episodes // per_iteration
        self.iterations_per_block = max(1, math.ceil(run.eval_every / per_iteration))
        self.total_blocks = math.ceil(self.total_iterations / self.iterations_per_block)
        self.chunk_blocks = run.chunk_blocks or max(1, math.ceil(self.total_blocks / 20))
        self.seeds = list(range(run.seed, run.seed + run.num_seeds))
        self.num_devices = split_devices(run.num_seeds, run.devices)
        self.mesh = Mesh(np.array(jax.devices()[: self.num_devices]), ("seeds",))
        self.compiled_ahead_s = 0.0  # see `compile`
        self.init_compile_s = 0.0  # see `initial_carries`
        local_seeds = run.num_seeds // self.num_devices
        self.seed_group = seed_group_size(
            local_seeds, self.algorithm.parallel_episodes, run.seed_group
        )
        self.eval_group = seed_group_size(
            local_seeds, run.eval_episodes, target=EVAL_GROUP_EPISODES
        )
        chunk = self._chunk
        if self.num_devices > 1:
            # Each device runs the whole chunk on its own seeds: no communication, and a
            # device whose seeds have all stopped skips its blocks.
            chunk = jax.shard_map(
                chunk,
                mesh=self.mesh,
                in_specs=(P("seeds"), P()),
                out_specs=(P("seeds"), P(None, "seeds")),
                check_vma=False,
            )
        self._chunk_fn = jax.jit(chunk, donate_argnums=0)

    # ---- pure, compiled part -------------------------------------------------------------
    def init_carry(self, seed: jax.Array) -> SeedCarry:
        init_key, train_key, eval_key = jax.random.split(jax.random.PRNGKey(seed), 3)
        zero = jnp.int32(0)
        return SeedCarry(
            algo_state=self.algorithm.init(init_key),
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
        stopped = carry.diverged | (carry.solved & carry.hit & self.run.early_stop)
        return ~stopped & (carry.iteration < self.total_iterations)

    def training_on_host(self, carries: SeedCarry) -> np.ndarray:
        """Which seeds still train, computed on the host from the few flags it needs (an
        eager `vmap` would compile a handful of small programs in every run)."""
        flags = ("diverged", "solved", "hit", "iteration")
        host = {flag: np.asarray(getattr(carries, flag)) for flag in flags}
        return self._training(carries.replace(**host))

    def _iteration(self, carry: SeedCarry, _) -> tuple[SeedCarry, dict]:
        key = jax.random.fold_in(carry.train_key, carry.iteration)
        new_state, metrics = self.algorithm.step(carry.algo_state, key)
        active = self._training(carry)
        # Policy parameters and losses; other state (e.g. a parent fitness of -inf) may be infinite.
        finite = _all_finite(self.algorithm.policy_params(new_state)) & _all_finite(metrics)
        keep = active & finite
        algo_state = jax.tree.map(
            lambda new, old: jnp.where(keep, new, old), new_state, carry.algo_state
        )
        diverging = active & ~finite
        episodes = jnp.where(active, metrics["train/episodes"], 0)
        steps = jnp.where(active, metrics["train/steps"], 0)
        hit_sources = sum(  # bit i: a training episode of kind `episode_sources[i]` hit
            (self._source_max(metrics, source) >= self.spec.threshold).astype(jnp.int32) << i
            for i, source in enumerate(self.episode_sources)
        )
        carry = carry.replace(
            algo_state=algo_state,
            iteration=carry.iteration + active,
            train_episodes=carry.train_episodes + episodes,
            train_steps=carry.train_steps + steps,
            hit=carry.hit | (active & (metrics["train/return_max"] >= self.spec.threshold)),
            diverged=carry.diverged | diverging,
            diverged_iteration=jnp.where(diverging, carry.iteration + 1, carry.diverged_iteration),
        )
        record = {
            "active": active,
            "iteration": carry.iteration,
            "train_episodes": carry.train_episodes,
            "train_steps": carry.train_steps,
            "return_mean": metrics["train/return_mean"],
            "return_max": metrics["train/return_max"],
            "iteration_episodes": episodes,
            "iteration_steps": steps,
            "hit_sources": jnp.where(active, hit_sources, 0),
        }
        return carry, record

    def _source_max(self, metrics: dict, source: str) -> jax.Array:
        """The best return of this iteration's training episodes of kind `source`."""
        if len(self.episode_sources) == 1:
            return metrics["train/return_max"]
        return metrics[f"train/return_max/{source}"]

    def evaluate(self, actor_params: Any, key: jax.Array, episodes: int | None = None) -> jax.Array:
        """Mean return of the current policy over `episodes` (default `eval_episodes`)."""
        actor = self.algorithm.actor
        greedy = self.run.eval_greedy

        def policy(obs, k):  # one policy, many episodes: multiply-adds (`networks.forward`)
            return networks.evaluation_action(actor, actor_params, obs, k, greedy)

        returns, _ = episode_returns(
            self.env, self.env_params, policy, key, self.spec.horizon,
            episodes or self.run.eval_episodes,
        )  # fmt: skip
        return returns.mean()

    def _train_block(self, carry: SeedCarry) -> tuple[SeedCarry, dict]:
        """The block's training iterations; `evaluated` marks the seeds its evaluation scores."""
        was_training = self._training(carry)
        carry, records = jax.lax.scan(self._iteration, carry, None, self.iterations_per_block)
        return carry, {"iterations": records, "evaluated": was_training & ~carry.diverged}

    def _eval_block(
        self, policy_params: Any, eval_keys: jax.Array, evaluated: jax.Array, block: jax.Array
    ) -> dict:
        """Evaluate a group of seeds' policies after a block (and confirm a pass, where
        asked); leading axis [seed] everywhere."""
        eval_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, block)
        eval_return = jax.vmap(self.evaluate)(policy_params, eval_keys)
        eval_return = jnp.where(evaluated, eval_return, jnp.nan)
        passed = evaluated & (eval_return >= self.spec.solve_score)
        eval_episodes = evaluated * self.run.eval_episodes
        confirm_return = jnp.full_like(eval_return, jnp.nan)
        if self.confirm_episodes:
            # Run only when a seed of the group passed (most evaluations fail); used and
            # charged only where one did. Its start states are not the evaluation's.
            def confirm() -> jax.Array:
                keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, 1)
                evaluate = lambda p, k: self.evaluate(p, k, self.confirm_episodes)  # noqa: E731
                return jax.vmap(evaluate)(policy_params, keys)

            confirm_return = jax.lax.cond(
                jnp.any(passed), confirm, lambda: jnp.full_like(eval_return, jnp.nan)
            )
            confirm_return = jnp.where(passed, confirm_return, jnp.nan)
            passed = passed & (confirm_return >= self.spec.solve_score)
            eval_episodes += jnp.isfinite(confirm_return) * self.confirm_episodes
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

    def _chunk(self, carries: SeedCarry, first_block: jax.Array) -> tuple[SeedCarry, dict]:
        def body(carries, offset):
            block = first_block + offset
            training = jax.vmap(self._training)(carries) & (block < self.total_blocks)
            carries, trained = self._in_groups(
                jax.vmap(self._train_block), self.seed_group, carries, training
            )
            evaluated = trained["evaluated"]
            # The groups take only what the evaluation reads (slicing every leaf of the
            # carries into groups and back cost a kernel per leaf and direction).
            policies = jax.vmap(self.algorithm.policy_params)(carries.algo_state)

            def score(_, params, keys, evaluated):  # nothing passes through the groups
                return (), self._eval_block(params, keys, evaluated, block)

            _, scores = self._in_groups(
                score, self.eval_group, (), evaluated, policies, carries.eval_key, evaluated
            )
            carries = carries.replace(
                eval_episodes=carries.eval_episodes + scores.pop("eval_episodes"),
                solved=carries.solved | scores.pop("passed"),
            )
            return carries, trained | scores

        return jax.lax.scan(body, carries, jnp.arange(self.chunk_blocks))

    # ---- host side -------------------------------------------------------------------------
    def initial_carries(self) -> SeedCarry:
        """Every seed's carry, created on the device that trains it.

        The compiled initialisation is kept like the chunk (see `compile`), and creating the
        carries in place spares a device-to-device split of every leaf (one small compile per
        leaf shape otherwise).
        """
        key = self.program_key
        init = _COMPILED_INITS.get(key) if key else None
        self.init_compile_s = 0.0
        if init is None:
            start = time.perf_counter()
            sharding = NamedSharding(self.mesh, P("seeds"))
            seeds = jax.ShapeDtypeStruct((len(self.seeds),), jnp.uint32)
            init = jax.jit(jax.vmap(self.init_carry), out_shardings=sharding)
            init = init.lower(seeds).compile()
            self.init_compile_s = time.perf_counter() - start
        _keep(_COMPILED_INITS, key, init)
        return init(jnp.asarray(self.seeds, dtype=jnp.uint32))

    @property
    def program_key(self) -> tuple | None:
        """Trainers of the same class and settings build the same programs: the key of this
        one's compiled programs in the process (None if a config field is unhashable)."""
        key = (type(self), self.run, self.algo_config)
        try:
            hash(key)
        except TypeError:
            return None
        return key

    def place(self, carries: SeedCarry) -> SeedCarry:
        """Put every seed's carry on the device that trains it."""
        return jax.device_put(carries, NamedSharding(self.mesh, P("seeds")))

    def compile(self, carries: SeedCarry) -> tuple[Any, float]:
        """The compiled chunk and the seconds compiling took (0 when reused).

        Trainers of the same class and settings build the same program, so a process compiles
        it once (a run and its resumption, repeated runs in a notebook or a test suite).
        A program compiled ahead (`compile_ahead`) is reused too; `compiled_ahead_s` then says
        how long that took, outside this run's wall time.
        """
        start = time.perf_counter()
        compiled, lowered = self._lower_unless_compiled(carries)
        if compiled is None:
            compiled = self._keep_compiled(lowered.compile())
        return compiled, time.perf_counter() - start if lowered is not None else 0.0

    def _lower_unless_compiled(self, carries: SeedCarry) -> tuple[Any, Any]:
        """`(compiled, None)` if this process has the chunk compiled, else `(None, lowered)`."""
        key = self.program_key
        compiled = _COMPILED_CHUNKS.pop(key, None) if key else None
        self.compiled_ahead_s = _COMPILED_AHEAD_S.pop(key, 0.0) if key else 0.0
        if compiled is not None:
            return self._keep_compiled(compiled), None
        return None, self._chunk_fn.lower(carries, jnp.int32(0))

    def _keep_compiled(self, compiled: Any) -> Any:
        _keep(_COMPILED_CHUNKS, self.program_key, compiled)
        return compiled

    def abstract_carries(self) -> SeedCarry:
        """The shapes, dtypes and shardings of `initial_carries()`, computing nothing."""
        seeds = jax.ShapeDtypeStruct((len(self.seeds),), jnp.uint32)
        sharding = NamedSharding(self.mesh, P("seeds"))
        return jax.tree.map(
            lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding),
            jax.eval_shape(jax.vmap(self.init_carry), seeds),
        )

    def start(self) -> tuple[SeedCarry, Any, float]:
        """The initial carries, the compiled chunk, and the seconds compiling took (0 when
        both were compiled before).

        The chunk is traced and lowered first (Python, one core), then XLA compiles it in a
        thread while this one builds the initialisation (0.5 to 1 s to compile cold): XLA's
        HLO passes run on one core, so the initialisation's compile takes the other; beside
        the tracing it slowed the tracing instead (benchmarks/README.md)."""
        begin = time.perf_counter()
        compiled, lowered = self._lower_unless_compiled(self.abstract_carries())
        with ThreadPoolExecutor(max_workers=1) as pool:
            chunk = pool.submit(lowered.compile) if lowered is not None else None
            carries = self.initial_carries()
            if chunk is not None:
                compiled = self._keep_compiled(chunk.result())
        compiled_now = lowered is not None or self.init_compile_s > 0
        return carries, compiled, time.perf_counter() - begin if compiled_now else 0.0


def compile_ahead(run: RunConfig, algo_config: Any) -> threading.Thread:
    """Compile the program of a later run in a background thread (`reproduce` compiles the
    next algorithm while the current one trains). Errors are left for the run itself to raise."""

    def work() -> None:
        with contextlib.suppress(Exception):
            trainer = Trainer(run, algo_config)
            start = time.perf_counter()
            trainer.start()
            if trainer.program_key:
                _COMPILED_AHEAD_S[trainer.program_key] = time.perf_counter() - start

    thread = threading.Thread(target=work, name="evoac-compile-ahead", daemon=True)
    thread.start()
    return thread


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write to a temporary file in the same directory, then rename over `path`."""
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; results are for sharing
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def versions() -> dict[str, str]:
    found = {}
    for package in ("evoac", "jax", "jaxlib", "gymnax", "optax", "flax", "evosax"):
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            found[package] = "unknown"
    return found


def prepare_out_dir(out: Path) -> Path:
    """Create `out` (and parents) or raise a one-line error if it cannot be written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe", delete=True):
            pass
    except OSError as err:
        raise EvoacError(f"--out {str(out)!r} is not writable: {err.strerror or err}") from None
    return out


def config_record(run: RunConfig, algo_config: Any) -> dict:
    return {
        "run": to_dict(run),
        "algo_config": to_dict(algo_config),
        "versions": versions(),
    }


def build_summary(
    trainer: Trainer, carries: SeedCarry, history: History, wall: float, compile_s: float
) -> dict:
    spec: EnvSpec = trainer.spec
    host = jax.tree.map(np.asarray, carries)
    per_seed = []
    for s, seed in enumerate(trainer.seeds):
        history.mark_solved(seed, spec.solve_score)
        if host.diverged[s]:
            status = "diverged"
        elif history.solved.get(seed) is not None:
            status = "solved"
        else:
            status = "budget"
        hit = history.first_hit_detail.get(seed, {})
        solve = history.solved_detail.get(seed, {})
        per_seed.append(
            {
                "seed": seed,
                "first_hit_episodes": history.first_hit.get(seed),
                "first_hit_iteration": history.first_hit_iteration.get(seed),
                "first_hit_steps": hit.get("steps"),
                "first_hit_episodes_lower": hit.get("episodes_lower"),
                "first_hit_steps_lower": hit.get("steps_lower"),
                "first_hit_source": hit.get("source"),
                "solved_episodes": history.solved.get(seed),
                "solved_iteration": solve.get("iteration"),
                "solved_steps": solve.get("steps"),
                "final_eval_return": history.final_eval.get(seed),
                "train_episodes": int(host.train_episodes[s]),
                "train_steps": int(host.train_steps[s]),
                "eval_episodes": int(host.eval_episodes[s]),
                "iterations": int(host.iteration[s]),
                "status": status,
                "diverged_iteration": int(host.diverged_iteration[s]) if host.diverged[s] else None,
            }
        )
    first_hits = [p["first_hit_episodes"] for p in per_seed]
    solves = [p["solved_episodes"] for p in per_seed]
    steps_total = int(sum(p["train_steps"] for p in per_seed))
    train_wall = max(wall - compile_s, 1e-9)
    return {
        "algo": trainer.run.algo,
        "env": trainer.run.env_id,
        "preset": trainer.run.preset,
        "variant": candidate_actions(trainer.run.algo, trainer.algo_config),
        "variants": list(variants(trainer.run.algo, trainer.algo_config)),
        "seeds": trainer.seeds,
        "threshold": spec.threshold,
        "solve_score": spec.solve_score,
        "max_episodes": trainer.run.max_episodes,
        "episodes_per_iteration": trainer.episodes_per_iteration,
        "iterations_per_evaluation": trainer.iterations_per_block,
        "episode_sources": list(trainer.episode_sources),
        "per_seed": per_seed,
        "aggregate": {
            "first_hit_episodes": analysis.describe(first_hits),
            "first_hit_iteration": analysis.describe([p["first_hit_iteration"] for p in per_seed]),
            "first_hit_rate": analysis.rate(first_hits),
            "solved_episodes": analysis.describe(solves),
            "solved_rate": analysis.rate(solves),
            "diverged": int(sum(p["status"] == "diverged" for p in per_seed)),
        },
        "wall_time_s": wall,
        "compile_time_s": compile_s,
        "compiled_ahead_s": trainer.compiled_ahead_s,  # compiled before the run, not in its wall
        "confirm_episodes": trainer.confirm_episodes,
        "devices": trainer.num_devices,
        "seed_group": trainer.seed_group,
        "eval_group": trainer.eval_group,
        "train_steps_total": steps_total,
        "eval_episodes_total": int(sum(p["eval_episodes"] for p in per_seed)),
        "steps_per_s": steps_total / train_wall,
    }


def save_results(
    out: Path, trainer: Trainer, carries: SeedCarry, history: History, summary: dict
) -> None:
    policy = jax.vmap(trainer.algorithm.policy_params)(carries.algo_state)
    atomic_write(out / "policy_params.msgpack", serialization.to_bytes(jax.device_get(policy)))
    atomic_write(out / "curves.csv", curves_csv(history, trainer.entry.generational))
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))


# ---- checkpoint and resume ---------------------------------------------------------------
#
# A run directory is written in this order: config.json, then checkpoint.msgpack after every
# chunk (replaced atomically), then policy_params.msgpack, curves.csv and last summary.json.
# So a directory with summary.json is finished, one with a checkpoint continues from it, and
# one with only config.json starts again from the beginning; a kill at any moment leaves one
# of these three states, and resuming replays the missing chunks exactly (iteration keys are
# `fold_in(train_key, iteration)`, block keys `fold_in(eval_key, block)`).

CHECKPOINT_FILE = "checkpoint.msgpack"
CHECKPOINT_FORMAT = "evoac-checkpoint/3"
RUN_FILES = (
    "summary.json",  # first: removing it first means a half-removed run never looks finished
    "config.json",
    CHECKPOINT_FILE,
    "curves.csv",
    "policy_params.msgpack",
    "eval.json",
)


def config_digest(record: dict) -> str:
    """A fingerprint of a run's settings (not of the package versions)."""
    canonical = json.dumps(
        {"run": record.get("run"), "algo_config": record.get("algo_config")}, sort_keys=True
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def _existing_run_files(out: Path) -> list[str]:
    return [name for name in RUN_FILES if (out / name).exists()] if out.is_dir() else []


def _remove_stale_temps(out: Path) -> None:
    """Temporary files of `atomic_write` that a kill left behind."""
    for name in RUN_FILES:
        for tmp in out.glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)


def check_out_dir(out: Path, overwrite: bool = False) -> None:
    """Raise a one-line error, touching nothing, if `out` cannot take a new run.

    An `out` that already holds a run is refused unless `overwrite`.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise EvoacError(f"--out {str(out)!r} is a file; expected a directory")
    found = _existing_run_files(out)
    if found and not overwrite:
        raise EvoacError(
            f"--out {str(out)!r} already holds a run ({found[0]}); use --resume {out} to "
            "continue it, --overwrite to replace it, or another --out"
        )


@contextlib.contextmanager
def lock_run_dir(out: Path, label: str = "--out") -> Iterator[None]:
    """Hold an advisory lock on the directory `out`: one evoac process per run directory.

    The kernel drops it when the process ends, however it ends, so a killed run never leaves
    a stale lock behind; no file is created.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no locking
        yield
        return
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EvoacError(
                f"{label} {str(out)!r} is in use by another evoac process; "
                "wait for it to end or stop it first"
            ) from None
        yield
    finally:
        os.close(fd)


@dataclass
class RunStatus:
    """What a run directory holds, read without training anything."""

    out: Path
    record: dict
    run: RunConfig
    algo_config: Any
    summary: dict | None
    """The summary of a finished run, else None."""
    next_block: int | None
    """The block the checkpoint continues from; None when there is no checkpoint yet."""
    total_blocks: int | None

    @property
    def finished(self) -> bool:
        return self.summary is not None


def read_run_config(out: Path, label: str = "--resume") -> tuple[dict, RunConfig, Any]:
    """`(record, run, algo_config)` from `out/config.json`; one-line errors name `label`."""
    out = Path(out)
    where = f"{label} {str(out)!r}"
    if not out.exists():
        raise EvoacError(f"{where}: no such directory; expected a run directory of evoac train")
    if not out.is_dir():
        raise EvoacError(f"{where} is not a directory; expected a run directory of evoac train")
    path = out / "config.json"
    if not path.exists():
        raise EvoacError(f"{where} is not an evoac run directory (no config.json)")
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EvoacError(f"{where}: config.json is corrupt ({err})") from None
    if not isinstance(record, dict) or not isinstance(record.get("run"), dict):
        raise EvoacError(f"{where}: config.json is corrupt (no 'run' settings)")
    try:
        run = from_dict(RunConfig, record["run"])
        algo_config = from_dict(get_entry(run.algo).config_cls, record.get("algo_config"))
    except EvoacError as err:
        raise EvoacError(f"{where}: config.json is invalid: {err}") from None
    return record, run, algo_config


def _read_checkpoint(out: Path, label: str) -> dict | None:
    path = out / CHECKPOINT_FILE
    if not path.exists():
        return None
    where = f"{label} {str(out)!r}: {CHECKPOINT_FILE} is corrupt"
    hint = "; delete it to restart the run from the beginning"
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as err:  # msgpack raises several unrelated types on bad input
        raise EvoacError(f"{where} ({type(err).__name__}){hint}") from None
    keys = {"digest", "next_block", "total_blocks", "leaves", "history", "history_columns"}
    if not isinstance(payload, dict) or "format" not in payload:
        raise EvoacError(f"{where} (missing fields){hint}")
    if payload["format"] != CHECKPOINT_FORMAT:
        found = payload["format"]
        raise EvoacError(f"{where} (format {found!r}, expected {CHECKPOINT_FORMAT}){hint}")
    if not keys <= set(payload):
        raise EvoacError(f"{where} (missing fields){hint}")
    return payload


def inspect_run(out: Path, label: str = "--resume") -> RunStatus:
    """Read and check a run directory (config, checkpoint header, summary) without training."""
    out = Path(out)
    record, run, algo_config = read_run_config(out, label)
    summary = None
    if (out / "summary.json").exists():
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            raise EvoacError(
                f"{label} {str(out)!r}: summary.json is corrupt; delete it to rebuild the "
                "results from the checkpoint"
            ) from None
    payload = _read_checkpoint(out, label)
    if payload is not None and payload["digest"] != config_digest(record):
        raise EvoacError(
            f"{label} {str(out)!r}: {CHECKPOINT_FILE} belongs to other settings than config.json"
        )
    return RunStatus(
        out=out,
        record=record,
        run=run,
        algo_config=algo_config,
        summary=summary,
        next_block=None if payload is None else int(payload["next_block"]),
        total_blocks=None if payload is None else int(payload["total_blocks"]),
    )


def _to_host(x: Any) -> np.ndarray:
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def save_checkpoint(
    out: Path,
    trainer: Trainer,
    carries: SeedCarry,
    history: History,
    next_block: int,
    digest: str,
    elapsed_s: float,
    compile_s: float,
    resumes: int,
) -> None:
    """Atomically write everything needed to continue the run from `next_block`."""
    leaves = jax.tree.leaves(carries)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "digest": digest,
        "seeds": list(trainer.seeds),
        "next_block": int(next_block),
        "total_blocks": int(trainer.total_blocks),
        "elapsed_s": float(elapsed_s),
        "compile_s": float(compile_s),
        "resumes": int(resumes),
        "leaves": {str(i): _to_host(x) for i, x in enumerate(leaves)},
        "history": json.dumps({name: getattr(history, name) for name in History.PER_SEED}),
        "history_columns": history.columns,
    }
    atomic_write(out / CHECKPOINT_FILE, serialization.msgpack_serialize(payload))


@dataclass
class Checkpoint:
    carries: SeedCarry
    history: History
    next_block: int
    elapsed_s: float
    compile_s: float
    resumes: int


def load_checkpoint(
    out: Path, trainer: Trainer, digest: str, label: str = "--resume"
) -> Checkpoint | None:
    """The checkpoint in `out` checked against `trainer`'s state layout; None if there is none."""
    payload = _read_checkpoint(out, label)
    if payload is None:
        return None
    where = f"{label} {str(out)!r}: {CHECKPOINT_FILE}"
    if payload["digest"] != digest:
        raise EvoacError(f"{where} belongs to other settings than config.json")
    seeds = jnp.asarray(trainer.seeds, dtype=jnp.uint32)
    template, treedef = jax.tree.flatten(jax.eval_shape(jax.vmap(trainer.init_carry), seeds))
    stored = payload["leaves"]
    if not isinstance(stored, dict) or len(stored) != len(template):
        raise EvoacError(f"{where} does not match this algorithm's state; delete it to restart")
    leaves = []
    for i, spec in enumerate(template):
        value = stored.get(str(i))
        is_key = jnp.issubdtype(spec.dtype, jax.dtypes.prng_key)
        expected_dtype = None if is_key else np.dtype(spec.dtype)
        if not isinstance(value, np.ndarray) or (
            not is_key and (value.shape != spec.shape or value.dtype != expected_dtype)
        ):
            raise EvoacError(f"{where} does not match this algorithm's state; delete it to restart")
        leaves.append(jax.random.wrap_key_data(value) if is_key else jnp.asarray(value))
    try:
        fields = json.loads(payload["history"])
        columns = payload["history_columns"]
        if set(fields) != set(History.PER_SEED) or set(columns) != set(ROW_COLUMNS):
            raise ValueError("history fields")
        lengths = {len(np.asarray(columns[name])) for name in ROW_COLUMNS}
        if len(lengths) != 1:
            raise ValueError("history columns")
        empty = empty_columns()
        # JSON turns the int seed keys of the per-seed dicts into strings.
        history = History(
            columns={name: np.asarray(columns[name], empty[name].dtype) for name in ROW_COLUMNS},
            **{name: {int(k): v for k, v in fields[name].items()} for name in History.PER_SEED},
        )
        next_block = int(payload["next_block"])
    except (TypeError, ValueError, AttributeError, KeyError):
        raise EvoacError(f"{where} is corrupt (history); delete it to restart") from None
    return Checkpoint(
        carries=jax.tree.unflatten(treedef, leaves),
        history=history,
        next_block=next_block,
        elapsed_s=float(payload.get("elapsed_s", 0.0)),
        compile_s=float(payload.get("compile_s", 0.0)),
        resumes=int(payload.get("resumes", 0)),
    )


def train(
    run: RunConfig,
    algo_config: Any | None = None,
    out: Path | None = None,
    progress: Any = True,
    *,
    overwrite: bool = False,
    resume: bool = False,
) -> dict:
    """Train `run.num_seeds` seeds; write the results into `out` if given; return the summary.

    An `out` holding another run is refused unless `overwrite` (replace it) or `resume`
    (continue it when its settings are these; a finished one is returned as it is).
    Everything is validated before anything is written.
    """
    start = time.perf_counter()
    if algo_config is None:
        algo_config = build_config(run.algo, run.preset)
    validate(algo_config)
    trainer = Trainer(run, algo_config)
    return run_trainer(trainer, out, progress, overwrite=overwrite, resume=resume, start=start)


def run_trainer(
    trainer: Trainer,
    out: Path | None = None,
    progress: Any = True,
    *,
    overwrite: bool = False,
    resume: bool = False,
    start: float | None = None,
) -> dict:
    """`train` for a `Trainer` built by the caller (e.g. a subclass); same arguments."""
    start = time.perf_counter() if start is None else start
    if overwrite and resume:
        raise EvoacError("--overwrite and --resume exclude each other; pick one")
    record = config_record(trainer.run, trainer.algo_config)
    if out is None:
        return _execute(trainer, None, record, progress, start)
    out = Path(out)
    if resume and _existing_run_files(out):
        with lock_run_dir(out, "--out"):
            status = inspect_run(out, label="--out")
            if config_digest(status.record) != config_digest(record):
                raise EvoacError(
                    f"--out {str(out)!r} holds a run with other settings; use --overwrite to "
                    "replace it or another --out"
                )
            if status.finished:
                return status.summary
            return _execute(trainer, out, status.record, progress, start, from_checkpoint=True)
    check_out_dir(out, overwrite)
    prepare_out_dir(out)
    with lock_run_dir(out, "--out"):
        for name in _existing_run_files(out):  # --overwrite: the old run's files, only those
            (out / name).unlink(missing_ok=True)
        _remove_stale_temps(out)
        atomic_write(out / "config.json", json.dumps(record, indent=2))
        return _execute(trainer, out, record, progress, start)


def resume(out: Path, progress: Any = True) -> dict:
    """Continue the run in `out` (its settings come from `out/config.json`) to the end.

    A finished run is left as it is and its summary returned. The results equal those of an
    uninterrupted run, however often and wherever it was stopped.
    """
    start = time.perf_counter()
    status = inspect_run(Path(out))
    if status.finished:
        return status.summary
    with lock_run_dir(status.out, "--resume"):
        status = inspect_run(status.out)  # again, under the lock: it may have ended meanwhile
        if status.finished:
            return status.summary
        trainer = Trainer(status.run, status.algo_config)
        return _execute(trainer, status.out, status.record, progress, start, from_checkpoint=True)


def _execute(
    trainer: Trainer,
    out: Path | None,
    record: dict,
    progress: Any,
    start: float,
    from_checkpoint: bool = False,
) -> dict:
    """Run the chunks from the checkpoint in `out` (if `from_checkpoint`) or from the start."""
    digest = config_digest(record)
    history, carries, next_block = History(), None, 0
    elapsed_before, compile_s, resumes = 0.0, 0.0, 0
    if from_checkpoint:
        checkpoint = load_checkpoint(out, trainer, digest)
        resumes = 1
        if checkpoint is not None:
            carries, history = trainer.place(checkpoint.carries), checkpoint.history
            next_block = checkpoint.next_block
            elapsed_before, compile_s = checkpoint.elapsed_s, checkpoint.compile_s
            resumes = checkpoint.resumes + 1
        _remove_stale_temps(out)

    def pending() -> bool:
        return next_block < trainer.total_blocks and bool(trainer.training_on_host(carries).any())

    compiled = None
    if carries is None:
        carries, compiled, compile_s = trainer.start()
    elif pending():
        compiled, seconds = trainer.compile(carries)
        compile_s += seconds
    with _progress(progress, trainer) as bar:
        if len(history):
            bar.update(trainer, carries, history)

        def record(out_chunk: dict, snapshot: SeedCarry | None, block: int, elapsed: float) -> None:
            history.add_chunk(
                trainer.seeds, out_chunk, trainer.spec.threshold, trainer.episode_sources
            )
            if out is not None:
                save_checkpoint(
                    out, trainer, snapshot, history, block, digest, elapsed, compile_s, resumes
                )
            if snapshot is not None:
                bar.update(trainer, snapshot, history)

        # Each chunk is recorded (history, checkpoint, progress) while the next one runs, so
        # the host's work does not leave the devices idle. The next call donates the carries:
        # the checkpoint and the progress bar read a host copy.
        finished = None
        while compiled is not None and pending():
            carries, out_chunk = compiled(carries, jnp.int32(next_block))
            next_block += trainer.chunk_blocks
            if finished is not None:
                record(*finished)
            snapshot = None
            if out is not None or bar.enabled:
                snapshot = jax.tree.map(lambda x: np.array(_to_host(x)), carries)
            elapsed = elapsed_before + time.perf_counter() - start
            finished = (out_chunk, snapshot, next_block, elapsed)
        if finished is not None:
            record(*finished)
    wall = elapsed_before + time.perf_counter() - start
    summary = build_summary(trainer, carries, history, wall, compile_s)
    summary["resumes"] = resumes
    if out is not None:
        save_results(out, trainer, carries, history, summary)
    return summary


class _progress:
    """A rich progress bar over training episodes (a no-op when disabled).

    `enabled` may be a running `rich.progress.Progress`, to which this run adds its own task
    (how `reproduce` shows one bar per algorithm under the bar of the whole experiment).
    """

    def __init__(self, enabled: Any, trainer: Trainer):
        self.enabled = bool(enabled)
        self.shared = enabled if hasattr(enabled, "add_task") else None
        self.total = trainer.run.max_episodes * trainer.run.num_seeds
        self.label = f"{trainer.run.algo} {trainer.run.env_id}"

    def __enter__(self):
        if self.shared is not None:
            self.progress = self.shared
        elif self.enabled:
            self.progress = make_progress()
            self.progress.start()
        if self.enabled:
            self.task = self.progress.add_task(self.label, total=self.total, stats="compiling")
        return self

    def update(self, trainer: Trainer, carries: SeedCarry, history: History) -> None:
        if not self.enabled:
            return
        episodes = np.asarray(carries.train_episodes)
        solved = int(np.asarray(carries.solved).sum())
        diverged = int(np.asarray(carries.diverged).sum())
        latest = history.latest(len(trainer.seeds) * trainer.iterations_per_block * 2)
        returns = [r["return_mean"] for r in latest.values()] or [float("nan")]
        maxima = [r["return_max"] for r in latest.values()] or [float("nan")]
        hits = sum(v is not None for v in history.first_hit.values())
        n = len(trainer.seeds)
        stats = (
            f"it {int(np.asarray(carries.iteration).max())} · eps {int(episodes.mean())}/seed · "
            f"return mean {np.mean(returns):.1f} max {np.max(maxima):.0f} · "
            f"hit {hits}/{n} · solved {solved}/{n}"
            + (f" · diverged {diverged}" if diverged else "")
        )
        # Seeds that stopped early count as done for the bar.
        done = np.where(~trainer.training_on_host(carries), trainer.run.max_episodes, episodes)
        self.progress.update(self.task, completed=int(done.sum()), stats=stats)

    def __exit__(self, *exc):
        if self.shared is None and self.enabled:
            self.progress.stop()
        return False


def make_progress() -> Any:
    """The rich progress display used by every evoac command."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[stats]}"),
    )
