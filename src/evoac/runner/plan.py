"""The plan of a run: its settings, budgets in iterations and blocks, devices and seed groups.

Everything here is decided on the host before anything compiles, from the `RunConfig`, the
algorithm (episodes per iteration, parallel episodes) and the environment's spec.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from evoac.config import FieldError, option
from evoac.envs import EnvSpec

MAX_SEED = 2**32 - 1  # seeds become uint32 PRNG keys


@dataclass(frozen=True)
class RunConfig:
    """Settings of a run that are not hyperparameters of the algorithm."""

    algo: str = option("a2c", "algorithm name")
    env_id: str = option("CartPole-v0", "environment id")
    preset: str = option(
        "default",
        "named configuration of the algorithm (default: the paper's on CartPole-v0 and "
        "MountainCar-v0, the env's tuned one elsewhere: benchmarks/zoo.md)",
    )
    seed: int = option(0, "first seed of a count of seeds (the seeds are seed, seed+1, ...)", low=0)
    num_seeds: int = option(10, "number of seeds trained at once", low=1)
    seed_ids: tuple[int, ...] = option(
        (),
        "the seeds, when not seed..seed+num_seeds-1 (num_seeds is their count)",
        low=0,
        high=MAX_SEED,
    )
    max_episodes: int = option(
        1000, "training-episode budget per seed (0: none, with a step budget)", low=0
    )
    max_steps: int = option(
        0,
        "training-step budget per seed: a seed stops after the iteration that reaches it (0: none)",
        low=0,
    )
    eval_every: int = option(50, "training episodes between evaluations", low=1)
    eval_marks: int = option(
        0,
        "with max_steps: evaluate after the whole iterations that can spend at most "
        "max_steps/eval_marks steps, about eval_marks times a run, in place of eval_every "
        "(0: every eval_every episodes)",
        low=0,
    )
    eval_episodes: int = option(100, "episodes per evaluation", low=1)
    eval_greedy: bool = option(
        True, "evaluate the greedy policy (argmax; continuous actions: the mean)"
    )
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
    vector_mode: str = option(
        "sync",
        "how a gymnasium/ID env's copies are stepped: sync, in this process one after the "
        "other; async, in worker processes (at most one per core) side by side",
        choices=("sync", "async"),
    )
    seed_group: int = option(
        0,
        "seeds a device steps side by side, group after group (0: up to 64 parallel "
        "episodes, see `seed_group_size`)",
        low=0,
    )

    def __post_init__(self) -> None:
        if isinstance(self.seed_ids, list | tuple) and self.seed_ids:
            object.__setattr__(self, "seed_ids", tuple(self.seed_ids))
            object.__setattr__(self, "num_seeds", len(self.seed_ids))

    @property
    def seeds(self) -> list[int]:
        """The ids of the run's seeds, in order; each seeds its own PRNG keys, so seed 5
        trains alike in any list or range it is part of."""
        if self.seed_ids:
            return list(self.seed_ids)
        return list(range(self.seed, self.seed + self.num_seeds))


def parse_seeds(text: str) -> int | tuple[int, ...]:
    """`"10"` -> 10 (a count); `"0,5,9"` -> (0, 5, 9) (seed ids; one seed: `"5,"`)."""
    parts = [part.strip() for part in text.split(",")]
    try:
        if len(parts) == 1:
            return int(parts[0])
        seeds = tuple(int(part) for part in parts if part)
        if seeds:
            return seeds
    except ValueError:
        pass
    raise FieldError(
        RunConfig,
        "num_seeds",
        text,
        "is not a count or a list of seeds; expected e.g. 10 or 0,5,9",
    )


def describe_seeds(seeds: Sequence[int]) -> str:
    """`0..9` for a contiguous range, else `0, 5, 9`."""
    seeds = list(seeds)
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}..{seeds[-1]}"
    return ", ".join(map(str, seeds))


def split_devices(num_seeds: int, requested: int = 0) -> int:
    """How many devices `num_seeds` seeds are split over: each device trains the same number.

    `requested` 0 takes the most devices, up to all of them, that divide the seeds evenly
    (100 seeds on 2 CPU devices: 2 x 50; 7 seeds: 1 x 7). Results depend on this number only
    through floating-point rounding (a batch of 50 compiles to other vector code than one of
    100), so the summary records it and `devices=N` pins it.
    """
    available = len(jax.devices())
    if requested > available:
        raise FieldError(
            RunConfig,
            "devices",
            requested,
            f"but this process has {available}; use 0 (all) or at most {available} (more CPU "
            "devices: EVOAC_CPU_DEVICES=N for the evoac command, "
            "evoac.configure_jax(cpu_devices=N) before importing jax in Python)",
        )
    if requested:
        if num_seeds % requested:
            raise FieldError(
                RunConfig,
                "devices",
                requested,
                f"does not divide the {num_seeds} seeds; use a divisor or 0",
            )
        return requested
    return max(d for d in range(1, min(available, num_seeds) + 1) if num_seeds % d == 0)


GROUP_EPISODES = 64
"""Parallel training episodes a device steps side by side, by default (see `seed_group_size`)."""
EVAL_GROUP_EPISODES = 500
"""The same for evaluation episodes: rollouts alone, which ran best about this wide (faster
than all of a device's seeds together or one seed at a time; benchmarks/LOG.md)."""


def seed_group_size(
    seeds_per_device: int, parallel_episodes: int, requested: int = 0, target: int = GROUP_EPISODES
) -> int:
    """How many of a device's seeds run side by side; the groups run one after the other.

    Wide batches are slow on a CPU: an A2C update over 2,500 learners' padded episodes streams
    tensors of 64 MB (many times the cache) through every layer, and a rollout steps until the
    longest of all its episodes has ended. A small group keeps its tensors in cache and stops
    at its own longest episode: ea2c trains faster one seed (50 learners) at a time than with
    all of a device's seeds side by side; a2c, one episode per seed, is fastest with all its
    seeds together. Queued ES candidates (`ES.lanes`) count as no parallel episodes: a queue
    never waits for its longest episode, so all of a device's seeds share one (one group also
    compiles faster: no loop over groups). The measurements are in benchmarks/LOG.md.
    `requested` 0 takes the largest divisor of the device's seeds with at most `target`
    parallel episodes (at least one seed). Training and evaluation are grouped
    apart (`seed_group`, `eval_group` of a `Trainer`). Results depend on the grouping only
    through floating-point rounding.
    """
    if requested:
        if seeds_per_device % requested:
            raise FieldError(
                RunConfig,
                "seed_group",
                requested,
                f"does not divide the {seeds_per_device} seeds of a device; use a divisor or 0",
            )
        return requested
    most = max(1, target // max(1, parallel_episodes))
    return max(g for g in range(1, min(most, seeds_per_device) + 1) if seeds_per_device % g == 0)


def check_seeds(run: RunConfig) -> None:
    """Raise a one-line error if the run's seeds go past `MAX_SEED`, repeat one, or give
    both a first seed and a list."""
    if run.seed_ids:
        if run.seed:
            raise FieldError(
                RunConfig, "seed", run.seed, "does not apply to a list of {seed_ids}; drop one"
            )
        repeated = sorted({s for s in run.seed_ids if run.seed_ids.count(s) > 1})
        if repeated:
            raise FieldError(
                RunConfig, "seed_ids", run.seed_ids, f"lists seed {repeated[0]} more than once"
            )
        return
    last_seed = run.seed + run.num_seeds - 1
    if last_seed > MAX_SEED:
        raise FieldError(
            RunConfig,
            "seed",
            run.seed,
            f"with {{num_seeds}}={run.num_seeds} gives seeds up to {last_seed}, past "
            f"{MAX_SEED}; lower one",
        )


@dataclass(frozen=True)
class Plan:
    """How one run is laid out: its budget in iterations and eval blocks, its devices and its
    groups of seeds. `Plan.make` derives it from the run, the algorithm and the env's spec."""

    episodes_per_iteration: int
    episode_sources: tuple[str, ...]
    """The kinds of training episode an iteration runs (first hits are traced to them); with
    more than one, `step` reports each kind's best return as `train/return_max/KIND`."""
    confirm_episodes: int
    total_iterations: int
    iterations_per_block: int
    total_blocks: int
    chunk_blocks: int
    seeds: list[int]
    num_devices: int
    mesh: Mesh
    """The devices the seeds are split over, along the axis "seeds"."""
    seed_group: int
    eval_group: int

    @classmethod
    def make(cls, run: RunConfig, algorithm: Any, spec: EnvSpec) -> Plan:
        """The plan of `run` for a built `algorithm`; one-line errors for budgets, device
        counts and seed groups that do not fit.

        The compiled program needs a static number of iterations: the episode budget's
        (`max_episodes // episodes_per_iteration`), or, with a step budget, at most the
        iterations its fewest possible steps per iteration (`step_range`) take to reach it,
        whichever is smaller. Blocks past a seed's end are skipped, so a loose bound costs
        little. With a step budget, `chunk_blocks` 0 plans about 20 chunks between the fewest
        and the most blocks the budget can take (their geometric mean).
        """
        per_iteration = algorithm.episodes_per_iteration
        fewest_steps, most_steps = algorithm.step_range
        bounds = []
        if run.max_episodes:
            if run.max_episodes < per_iteration:
                raise FieldError(
                    RunConfig,
                    "max_episodes",
                    run.max_episodes,
                    f"is below one iteration of {run.algo}, {per_iteration} episodes; use at "
                    f"least {per_iteration}",
                )
            bounds.append(run.max_episodes // per_iteration)
        if run.max_steps:
            if run.max_steps < fewest_steps:
                raise FieldError(
                    RunConfig,
                    "max_steps",
                    run.max_steps,
                    f"is below one iteration of {run.algo}, at least {fewest_steps} steps; "
                    f"use at least {fewest_steps}, or 0 for no step budget",
                )
            bounds.append(math.ceil(run.max_steps / fewest_steps))
        if not bounds:
            raise FieldError(
                RunConfig,
                "max_episodes",
                0,
                "and {max_steps}=0 leave no training budget; give either one >= 1",
            )
        total_iterations = min(bounds)
        if run.eval_marks and not run.max_steps:
            raise FieldError(
                RunConfig,
                "eval_marks",
                run.eval_marks,
                "spaces evaluations over a step budget; give {max_steps} too, or use "
                "{eval_every} (episodes)",
            )
        if run.eval_marks:  # the same marks in steps for algorithms of any iteration size
            per_block = max(1, run.max_steps // run.eval_marks // most_steps)
        else:
            per_block = max(1, math.ceil(run.eval_every / per_iteration))
        # An evaluation interval past the budget makes one block of the budget, not a block
        # whose iterations past the budget would all run masked.
        iterations_per_block = min(total_iterations, per_block)
        total_blocks = math.ceil(total_iterations / iterations_per_block)
        likely_blocks = total_blocks
        if run.max_steps:
            fewest_blocks = math.ceil(
                min(total_iterations, math.ceil(run.max_steps / most_steps)) / iterations_per_block
            )
            likely_blocks = math.sqrt(fewest_blocks * total_blocks)
        num_devices = split_devices(run.num_seeds, run.devices)
        local_seeds = run.num_seeds // num_devices
        return cls(
            episodes_per_iteration=per_iteration,
            episode_sources=tuple(algorithm.episode_sources),
            confirm_episodes=(
                spec.confirm_episodes if run.confirm_episodes < 0 else run.confirm_episodes
            ),
            total_iterations=total_iterations,
            iterations_per_block=iterations_per_block,
            total_blocks=total_blocks,
            chunk_blocks=run.chunk_blocks or max(1, math.ceil(likely_blocks / 20)),
            seeds=run.seeds,
            num_devices=num_devices,
            mesh=Mesh(np.array(jax.devices()[:num_devices]), ("seeds",)),
            seed_group=seed_group_size(local_seeds, algorithm.parallel_episodes, run.seed_group),
            eval_group=seed_group_size(local_seeds, run.eval_episodes, target=EVAL_GROUP_EPISODES),
        )

    @property
    def seed_sharding(self) -> NamedSharding:
        """Every seed's data on the device that trains it (leading axis: seeds)."""
        return NamedSharding(self.mesh, P("seeds"))
