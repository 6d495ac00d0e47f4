"""`Trainer`: a run's program, compiled once per process and placed on its devices.

A trainer builds the environment, the algorithm, the `Plan` and the `Program` of one
`RunConfig` + algorithm config. Compiled chunks and initialisations are kept per process
(keyed by trainer class and settings), so a run and its resumption, repeated runs in a
notebook or a test suite, and a run compiled ahead (`compile_ahead`) compile once; compiled
programs are also kept on disk across processes (`enable_compilation_cache`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp

from evoac.algorithms.algorithm import Algorithm, missing_members
from evoac.algorithms.registry import get_entry
from evoac.config import validate
from evoac.envs import host, make_env
from evoac.envs.host import HostEnvPool
from evoac.errors import EvoacError
from evoac.jax_setup import unsplit_cpu_hint
from evoac.runner.plan import Plan, RunConfig, check_seeds
from evoac.runner.program import Program, SeedCarry

_COMPILED_CHUNKS: dict[tuple, Any] = {}  # (Trainer class, RunConfig, algo config) -> executable
_COMPILED_CHUNKS_KEPT = 8
_COMPILED_INITS: dict[tuple, Any] = {}  # same keys: the compiled `initial_carries`
_COMPILED_AHEAD_S: dict[tuple, float] = {}  # same keys: seconds `compile_ahead` spent


def _keep(cache: dict, key: tuple | None, value: Any) -> None:
    """Remember `value` under `key` (most recently used last), at most `_COMPILED_CHUNKS_KEPT`."""
    if key is None:
        return
    cache.pop(key, None)
    cache[key] = value
    while len(cache) > _COMPILED_CHUNKS_KEPT:
        cache.pop(next(iter(cache)))


COMPILATION_CACHE_ENV = "EVOAC_COMPILATION_CACHE"


def enable_compilation_cache() -> str | None:
    """Keep compiled programs on disk, so that a later run of the same shapes skips XLA.

    The directory is `$EVOAC_COMPILATION_CACHE`, else `$XDG_CACHE_HOME/evoac/jax` (default
    `~/.cache/evoac/jax`); `EVOAC_COMPILATION_CACHE=0` turns it off, and a directory already
    set in `jax.config` is kept. JAX keys the cache on the program, its compile options and
    the JAX version, so a stale entry is never used. Programs are kept whatever their compile
    time (JAX's default keeps only those over a second, which left out the initialisation,
    compiled again in every process). Returns the directory in use, if any.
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


@functools.cache
def _hint_unsplit_cpu() -> None:
    """Warn once per process where the seeds could use more CPU devices than JAX has."""
    hint = unsplit_cpu_hint()
    if hint:
        warnings.warn(hint, stacklevel=4)


def _plan_attribute(name: str) -> property:
    return property(lambda self: getattr(self.plan, name), doc=f"`Plan.{name}` of this run.")


class Trainer(Program):
    """Builds the algorithm and the compiled chunk for one `RunConfig` + algorithm config."""

    def __init__(self, run: RunConfig, algo_config: Any):
        enable_compilation_cache()  # before the first compilation of this process, if it can
        _hint_unsplit_cpu()
        validate(run)
        self.algo_config = algo_config
        self.entry = get_entry(run.algo)
        check_seeds(run)
        if run.env_id.startswith(host.PREFIX) and not self.entry.host_envs:
            raise EvoacError(
                f"--env {run.env_id}: {run.algo} copies running env states, which envs stepped "
                "on the host cannot be; train it on a JAX env (CartPole-v1, brax/NAME, your "
                "own) or pick another algorithm"
            )
        env, env_params, spec = make_env(run.env_id, run.vector_mode)
        # Schedules over the run's length (ppo's anneal_iterations=0) are resolved once the
        # plan knows it; the plan does not depend on them, so a stand-in length plans it.
        run_length = getattr(type(algo_config), "for_run", None)
        planned = run_length(algo_config, 1) if run_length else algo_config
        algorithm = self.entry.build(planned, env, env_params, spec.horizon)
        if not isinstance(algorithm, Algorithm):  # a registration that misses the contract
            raise EvoacError(
                f"{run.algo} builds a {type(algorithm).__name__}, which is not an "
                f"evoac.algorithms.algorithm.Algorithm: it lacks "
                f"{', '.join(missing_members(algorithm, Algorithm))}"
            )
        plan = Plan.make(run, algorithm, spec)
        resolved = run_length(algo_config, plan.total_iterations) if run_length else algo_config
        if resolved != algo_config:
            self.algo_config = resolved
            algorithm = self.entry.build(resolved, env, env_params, spec.horizon)
        super().__init__(run, env, env_params, spec, algorithm, plan)
        self.compiled_ahead_s = 0.0  # see `compile`
        self.init_compile_s = 0.0  # see `initial_carries`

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
            sharding = self.plan.seed_sharding
            seeds = jax.ShapeDtypeStruct((len(self.seeds),), jnp.uint32)
            init = jax.jit(jax.vmap(self.init_carry), out_shardings=sharding)
            init = init.lower(seeds, *self.lane_args).compile()
            self.init_compile_s = time.perf_counter() - start
        _keep(_COMPILED_INITS, key, init)
        return init(jnp.asarray(self.seeds, dtype=jnp.uint32), *self.lane_args)

    @property
    def program_key(self) -> tuple | None:
        """Trainers of the same class and settings build the same programs: the key of this
        one's compiled programs in the process (None if a config field is unhashable)."""
        if isinstance(getattr(self.env, "pool", None), HostEnvPool):
            return None  # its program calls this env's own envs, which the run closes at its end
        # The preset is only a name: the config holds what it set.
        key = (type(self), dataclasses.replace(self.run, preset=""), self.algo_config)
        try:
            hash(key)
        except TypeError:
            return None
        return key

    def place(self, carries: SeedCarry) -> SeedCarry:
        """Put every seed's carry on the device that trains it."""
        return jax.device_put(carries, self.plan.seed_sharding)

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
        return None, self.chunk_fn.lower(carries, jnp.int32(0), *self.lane_args)

    def _keep_compiled(self, compiled: Any) -> Any:
        _keep(_COMPILED_CHUNKS, self.program_key, compiled)
        return compiled

    def abstract_carries(self) -> SeedCarry:
        """The shapes, dtypes and shardings of `initial_carries()`, computing nothing."""
        seeds = jax.ShapeDtypeStruct((len(self.seeds),), jnp.uint32)
        sharding = self.plan.seed_sharding
        return jax.tree.map(
            lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding),
            jax.eval_shape(jax.vmap(self.init_carry), seeds, *self.lane_args),
        )

    def start(self) -> tuple[SeedCarry, Any, float]:
        """The initial carries, the compiled chunk, and the seconds compiling took (0 when
        both were compiled before).

        The chunk is traced and lowered first (Python, one core), then XLA compiles it in a
        thread while this one builds the initialisation: XLA's HLO passes run on one core, so
        the initialisation's compile takes the other; beside the tracing it slowed the
        tracing instead (benchmarks/LOG.md)."""
        begin = time.perf_counter()
        compiled, lowered = self._lower_unless_compiled(self.abstract_carries())
        with ThreadPoolExecutor(max_workers=1) as pool:
            chunk = pool.submit(lowered.compile) if lowered is not None else None
            carries = self.initial_carries()
            if chunk is not None:
                compiled = self._keep_compiled(chunk.result())
        compiled_now = lowered is not None or self.init_compile_s > 0
        return carries, compiled, time.perf_counter() - begin if compiled_now else 0.0


# The plan's numbers, read as the trainer's own (`trainer.total_blocks`).
for _name in (f.name for f in dataclasses.fields(Plan)):
    setattr(Trainer, _name, _plan_attribute(_name))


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
