"""Train many seeds as one compiled program; the only part of evoac that does I/O.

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
or on the other seeds in the batch. A seed stops training (and spending episodes) at its
budget (the iterations of `max_episodes`; with `max_steps`, after the iteration that brings
its training steps to the step budget), once it is solved (with `early_stop`), or if it
diverges; the run ends when no seed is still training.

Modules, one job each (the names below are re-exported here):

    plan      `RunConfig`; the `Plan` of a run: budgets in iterations and blocks (episode and
              step budgets, from each algorithm's `step_range`), devices
              (`split_devices`), seed groups (`seed_group_size`)
    program   `SeedCarry` and the `Program`: iteration, block, evaluation, chunk (pure, traced)
    compile   `Trainer` (a `Program` built for a run, compiled once per process), the compile
              caches, `compile_ahead`, `enable_compilation_cache`
    history   `History`: the rows of a run, first hits and solves; curves.csv
    summary   `build_summary`: summary.json
    rundir    a run directory: atomic writes, lock, config.json, checkpoints, results files,
              `inspect_run`
    progress  the progress bar
    driver    `train`, `run_trainer`, `resume`: the loop over chunks
    batched   `train_batched`, `batchable_fields`: trials that differ only in batchable
              numbers (learning rates, gamma, ...) as one program over trials x seeds
"""

from evoac.runner.batched import batchable_fields, train_batched
from evoac.runner.compile import (
    COMPILATION_CACHE_ENV,
    Trainer,
    compile_ahead,
    enable_compilation_cache,
)
from evoac.runner.driver import resume, run_trainer, train, train_in_memory
from evoac.runner.history import CURVE_COLUMNS, ROW_COLUMNS, History, curves_csv, empty_columns
from evoac.runner.plan import (
    EVAL_GROUP_EPISODES,
    GROUP_EPISODES,
    MAX_SEED,
    Plan,
    RunConfig,
    check_seeds,
    seed_group_size,
    split_devices,
)
from evoac.runner.program import Program, SeedCarry
from evoac.runner.progress import RunProgress, make_progress
from evoac.runner.rundir import (
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    RUN_FILES,
    Checkpoint,
    RunStatus,
    atomic_write,
    check_out_dir,
    checkpoint_bytes,
    config_digest,
    config_record,
    existing_run_files,
    inspect_run,
    load_checkpoint,
    lock_run_dir,
    prepare_out_dir,
    read_run_config,
    remove_stale_temps,
    result_files,
    save_checkpoint,
    save_results,
    settings_of_record,
    to_host,
    versions,
)
from evoac.runner.summary import build_summary

__all__ = [
    "CHECKPOINT_FILE",
    "CHECKPOINT_FORMAT",
    "COMPILATION_CACHE_ENV",
    "CURVE_COLUMNS",
    "EVAL_GROUP_EPISODES",
    "GROUP_EPISODES",
    "MAX_SEED",
    "ROW_COLUMNS",
    "RUN_FILES",
    "Checkpoint",
    "History",
    "Plan",
    "Program",
    "RunConfig",
    "RunProgress",
    "RunStatus",
    "SeedCarry",
    "Trainer",
    "atomic_write",
    "batchable_fields",
    "build_summary",
    "check_out_dir",
    "check_seeds",
    "checkpoint_bytes",
    "compile_ahead",
    "config_digest",
    "config_record",
    "curves_csv",
    "empty_columns",
    "enable_compilation_cache",
    "existing_run_files",
    "inspect_run",
    "load_checkpoint",
    "lock_run_dir",
    "make_progress",
    "prepare_out_dir",
    "read_run_config",
    "remove_stale_temps",
    "result_files",
    "resume",
    "run_trainer",
    "save_checkpoint",
    "save_results",
    "seed_group_size",
    "settings_of_record",
    "split_devices",
    "to_host",
    "train",
    "train_batched",
    "train_in_memory",
    "versions",
]
