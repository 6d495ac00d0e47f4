"""Trials that differ only in batchable numbers (learning rates, noise std, gamma,
coefficients), trained as one compiled program.

A batch of K trials of N seeds runs as one program over K x N lanes (trial-major): the
program's vmap over seeds is a vmap over lanes, and each lane builds its algorithm inside the
trace from the config with its own values of the fields that differ (`Program.algorithm_for`),
so `optax.adam(lr)` and `gamma * x` take traced values. A field is batchable where its config
says so (`config.option(..., batchable=True)`): a number that changes no array shape and no
Python control flow; `tests/runner/test_batched.py` traces every algorithm with each of its
batchable fields batched. The values are arguments of the compiled program, not constants, so
another batch of the same shapes reuses it.

Each trial still gets an ordinary run directory (config.json, checkpoint, curves.csv,
summary.json; identical in format to `driver.train`'s, and resumable alone by `evoac train
--resume`); its summary adds a `batch` entry saying how the batch was laid out. Per-seed
results equal those of the trial run alone up to float rounding (the tests bound it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evoac.algorithms.registry import get_entry, resolve_preset
from evoac.config import FieldError, apply_overrides, validate
from evoac.errors import EvoacError
from evoac.runner import rundir
from evoac.runner.compile import Trainer
from evoac.runner.driver import partial_summary
from evoac.runner.history import CurvesFile, History
from evoac.runner.plan import Plan, RunConfig
from evoac.runner.program import Program, SeedCarry
from evoac.runner.progress import RunProgress
from evoac.runner.summary import build_summary


def batchable_fields(algo: str) -> frozenset[str]:
    """The config fields of `algo` whose values trials of one batch may differ in."""
    config_cls = get_entry(algo).config_cls
    return frozenset(f.name for f in dataclasses.fields(config_cls) if f.metadata.get("batchable"))


def varying_fields(algo: str, algo_configs: Sequence[Any]) -> tuple[str, ...]:
    """The fields whose values differ between `algo_configs` (in field order); a one-line
    `FieldError` for the first one that is not batchable."""
    config_cls = get_entry(algo).config_cls
    batchable = batchable_fields(algo)
    varying = []
    for field in dataclasses.fields(config_cls):
        values = tuple(getattr(config, field.name) for config in algo_configs)
        if len(set(values)) < 2:
            continue
        if field.name not in batchable:
            raise FieldError(
                config_cls,
                field.name,
                values,
                "is not batchable: it changes array shapes or the program's control flow; "
                f"batch only {', '.join(sorted(batchable)) or 'no field'} of {algo}, or train "
                "these trials apart",
            )
        varying.append(field.name)
    return tuple(varying)


def batch_configs(algo: str, algo_config: Any, item: str) -> tuple[str, list[Any]]:
    """`--batch FIELD=a,b,c`: the field and `algo_config` with it at each value, in order;
    one-line errors name `--batch`."""
    name, sep, text = (part.strip() for part in item.partition("="))
    values = [value.strip() for value in text.split(",") if value.strip()]
    if not sep or not name or not values:
        raise EvoacError(f"--batch {item!r} is not of the form field=a,b,c")
    batchable = batchable_fields(algo)
    if name not in batchable:
        raise EvoacError(
            f"--batch {name} is not batchable for {algo} (it changes array shapes or the "
            f"program's control flow, or is no field); batchable: {', '.join(sorted(batchable))}"
        )
    try:
        configs = [apply_overrides(algo_config, {name: value}) for value in values]
    except FieldError as err:
        raise EvoacError(f"--batch {err.named(lambda _cls, field: field)}") from None
    numbers = [getattr(config, name) for config in configs]
    if len(set(numbers)) < len(numbers):
        raise EvoacError(f"--batch {item!r} gives a value more than once")
    return name, configs


def train_batch_option(
    run: RunConfig, algo_config: Any, item: str, out: Path, progress: Any = True
) -> list[tuple[Path, dict]]:
    """`evoac train --batch FIELD=a,b,c --out OUT`: each value's run directory
    (`OUT/FIELD=value`) and summary, trained as one batch."""
    name, configs = batch_configs(run.algo, algo_config, item)
    outs = [Path(out) / f"{name}={getattr(config, name)}" for config in configs]
    return list(zip(outs, train_batched(run, configs, outs, progress), strict=True))


class BatchedTrainer(Trainer):
    """The trainer of a batch: one `Trainer` per trial (`trials`, each what the trial run alone
    would build: records, checkpoints and summaries are theirs), and the compiled program over
    all their lanes."""

    def __init__(self, run: RunConfig, algo_configs: Sequence[Any]):
        if not algo_configs:
            raise EvoacError("a batch needs at least one algorithm config; got none")
        config_cls = get_entry(run.algo).config_cls
        for config in algo_configs:
            if type(config) is not config_cls:
                raise EvoacError(
                    f"a batch of {run.algo} takes {config_cls.__name__} configs; got "
                    f"{type(config).__name__}"
                )
        self.trials = [Trainer(run, validate(config)) for config in algo_configs]
        self.varying = varying_fields(run.algo, algo_configs)
        first = self.trials[0]
        per_trial = len(first.seeds)
        lanes_run = dataclasses.replace(
            run, seed=0, seed_ids=(), num_seeds=per_trial * len(self.trials)
        )
        plan = Plan.make(lanes_run, first.algorithm, first.spec)
        plan = dataclasses.replace(plan, seeds=first.seeds * len(self.trials))
        lane_values = {
            name: np.repeat(
                np.asarray([getattr(c, name) for c in algo_configs], np.float32), per_trial
            )
            for name in self.varying
        }
        # The program does not depend on the varying values: they are its arguments.
        defaults = config_cls()
        self.algo_config = dataclasses.replace(
            first.algo_config, **{name: getattr(defaults, name) for name in self.varying}
        )
        self.entry = first.entry
        Program.__init__(
            self, lanes_run, first.env, first.env_params, first.spec, first.algorithm, plan,
            jax.device_put(lane_values, plan.seed_sharding),
        )  # fmt: skip
        self.compiled_ahead_s = 0.0
        self.init_compile_s = 0.0

    def algorithm_for(self, lane_values: dict) -> Any:
        """The algorithm of one lane: its trial's config, the varying fields traced values."""
        if not lane_values:
            return self.algorithm
        config = dataclasses.replace(self.algo_config, **lane_values)
        return self.entry.build(config, self.env, self.env_params, self.spec.horizon)

    @property
    def program_key(self) -> tuple | None:
        key = super().program_key
        return None if key is None else (*key, self.varying)

    def lanes(self, trial: int) -> slice:
        """The lanes (seeds of the batch) of trial number `trial`."""
        per_trial = len(self.trials[0].seeds)
        return slice(trial * per_trial, (trial + 1) * per_trial)


@dataclass
class _Trial:
    """One trial's side of a batch: where it writes and what it has so far."""

    trainer: Trainer
    out: Path | None
    record: dict
    history: History = dataclasses.field(default_factory=History)
    resumes: int = 0
    summary: dict | None = None  # set once finished

    @property
    def digest(self) -> str:
        return rundir.config_digest(self.record)


class _BatchHistory:
    """What the progress bar reads of a batch's histories, as if they were one run's."""

    def __init__(self, trials: Sequence[_Trial]):
        self.histories = [trial.history for trial in trials]

    @property
    def first_hit(self) -> dict:
        return {(i, s): v for i, h in enumerate(self.histories) for s, v in h.first_hit.items()}

    def latest(self, count: int) -> dict:
        share = max(1, count // len(self.histories))
        return {
            (i, s): row for i, h in enumerate(self.histories) for s, row in h.latest(share).items()
        }


def train_batched(
    run: RunConfig,
    algo_configs: Sequence[Any],
    outs: Sequence[Path] | None = None,
    progress: Any = True,
    *,
    resume: bool = False,
) -> list[dict]:
    """Train the trials `run` x each of `algo_configs` as one compiled program; write each
    trial's run directory into `outs` (one per config) if given; return their summaries.

    The configs may differ only in `batchable_fields(run.algo)` (else a one-line
    `FieldError` naming the field). An `out` holding a run is refused unless `resume` and its
    settings are its trial's: then the batch continues every unfinished trial from its
    checkpoint (trials whose checkpoints are at different blocks run as one batch each),
    and a finished one is returned as it is. Everything is validated before anything is
    written.
    """
    start = time.perf_counter()
    run = dataclasses.replace(run, preset=resolve_preset(run.algo, run.preset, run.env_id))
    batch = BatchedTrainer(run, algo_configs)
    trials = [
        _Trial(trainer, None, rundir.config_record(trainer.run, trainer.algo_config))
        for trainer in batch.trials
    ]
    if outs is None:
        _train_group(batch, trials, progress, start)
        return [trial.summary for trial in trials]
    outs = [Path(out) for out in outs]
    if len(outs) != len(trials):
        raise EvoacError(f"a batch of {len(trials)} configs needs as many outs; got {len(outs)}")
    if len({out.resolve() for out in outs}) != len(outs):
        raise EvoacError("the outs of a batch must be distinct directories")
    resuming = [resume and bool(rundir.existing_run_files(out)) for out in outs]
    for trial, out, again in zip(trials, outs, resuming, strict=True):
        trial.out = out
        if again:
            _check_resumable(trial)
        else:
            rundir.check_out_dir(out)
    with contextlib.ExitStack() as locks:
        for trial, again in zip(trials, resuming, strict=True):
            rundir.prepare_out_dir(trial.out)
            locks.enter_context(rundir.lock_run_dir(trial.out, "--out"))
            if again:  # again, under the lock: it may have ended meanwhile
                status = _check_resumable(trial)
                trial.summary = status.summary
                trial.record = status.record
            else:
                rundir.remove_stale_temps(trial.out)
                rundir.atomic_write(trial.out / "config.json", json.dumps(trial.record, indent=2))
        _resume_trials(run, trials, resuming, progress, start)
    return [trial.summary for trial in trials]


def _check_resumable(trial: _Trial) -> rundir.RunStatus:
    status = rundir.inspect_run(trial.out, label="--out")
    if rundir.config_digest(status.record) != trial.digest:
        raise EvoacError(
            f"--out {str(trial.out)!r} holds a run with other settings than its trial of the "
            "batch; use another out"
        )
    return status


def _resume_trials(
    run: RunConfig, trials: list[_Trial], resuming: list[bool], progress: Any, start: float
) -> None:
    """Train every unfinished trial: those at the same block (a fresh one at block 0) as one
    batch, continuing from their checkpoints."""
    groups: dict[int, list[tuple[_Trial, Any]]] = {}
    for trial, again in zip(trials, resuming, strict=True):
        if trial.summary is not None:
            continue
        checkpoint = None
        if again:
            checkpoint = rundir.load_checkpoint(trial.out, trial.trainer, trial.digest, "--out")
            trial.resumes = 1 if checkpoint is None else checkpoint.resumes + 1
            rundir.remove_stale_temps(trial.out)
        block = 0 if checkpoint is None else checkpoint.next_block
        groups.setdefault(block, []).append((trial, checkpoint))
    for block, members in sorted(groups.items()):
        group = [trial for trial, _ in members]
        batch = BatchedTrainer(run, [trial.trainer.algo_config for trial in group])
        for trial, trainer in zip(group, batch.trials, strict=True):
            trial.trainer = trainer
        checkpoints = [checkpoint for _, checkpoint in members]
        if block == 0:
            _train_group(batch, group, progress, start)
            continue
        for trial, checkpoint in zip(group, checkpoints, strict=True):
            trial.history = checkpoint.history
        carries = jax.tree.map(
            lambda *leaves: jnp.concatenate(leaves), *[c.carries for c in checkpoints]
        )
        carries = batch.place(carries)
        elapsed = max(checkpoint.elapsed_s for checkpoint in checkpoints)
        compile_s = max(checkpoint.compile_s for checkpoint in checkpoints)
        _train_group(batch, group, progress, start, (carries, block, elapsed, compile_s))


def _train_group(
    batch: BatchedTrainer,
    trials: list[_Trial],
    progress: Any,
    start: float,
    resumed: tuple[SeedCarry, int, float, float] | None = None,
) -> None:
    """Run the batch's chunks from the start or from `resumed` (carries, next block, elapsed
    and compile seconds before), record each trial's part, and set the trials' summaries."""
    carries, next_block, elapsed_before, compile_s = resumed or (None, 0, 0.0, 0.0)
    curves = [CurvesFile(batch.entry.generational) for _ in trials]
    # How the batch ran: its trials share the layout, the wall time and the compile time.
    layout = {
        "trials": len(trials),
        "fields": list(batch.varying),
        "lanes": len(batch.seeds),
        "devices": batch.num_devices,
        "seed_group": batch.seed_group,
        "eval_group": batch.eval_group,
    }
    with RunProgress(progress, batch) as bar:
        bar.label += f" ({len(trials)} trials)"
        if carries is None:
            carries, compiled, compile_s = batch.start()
        else:
            compiled, seconds = batch.compile(carries)
            compile_s += seconds
        bar.compiled(carries)

        def record_chunk(out_chunk: dict, snapshot: SeedCarry, block: int, elapsed: float) -> None:
            out_chunk = jax.tree.map(np.asarray, out_chunk)
            for i, trial in enumerate(trials):
                lanes = batch.lanes(i)
                part = jax.tree.map(lambda x, lanes=lanes: x[:, lanes], out_chunk)
                mine = jax.tree.map(lambda x, lanes=lanes: x[lanes], snapshot)
                trainer = trial.trainer
                trial.history.add_chunk(
                    trainer.seeds, part, trainer.spec.threshold, trainer.episode_sources
                )
                if trial.out is not None:
                    rundir.save_checkpoint(
                        trial.out, trainer, mine, trial.history, block, trial.digest,
                        elapsed, compile_s, trial.resumes,
                    )  # fmt: skip
                    partial = partial_summary(
                        trainer, mine, trial.history, block, elapsed, compile_s
                    )
                    partial |= {"resumes": trial.resumes, "batch": layout}
                    rundir.save_progress(trial.out, curves[i], trial.history, partial)
            bar.update(batch, snapshot, _BatchHistory(trials))

        def pending() -> bool:
            return next_block < batch.total_blocks and bool(batch.training_on_host(carries).any())

        # As `driver._execute`: each chunk is recorded while the next one runs.
        finished = None
        while pending():
            carries, out_chunk = compiled(carries, jnp.int32(next_block), *batch.lane_args)
            next_block += batch.chunk_blocks
            if finished is not None:
                record_chunk(*finished)
            snapshot = jax.tree.map(lambda x: np.array(rundir.to_host(x)), carries)
            finished = (out_chunk, snapshot, next_block, elapsed_before + _since(start))
        if finished is not None:
            record_chunk(*finished)
    wall = elapsed_before + _since(start)
    host = jax.tree.map(lambda x: np.array(rundir.to_host(x)), carries)
    for i, trial in enumerate(trials):
        lanes = batch.lanes(i)
        mine = jax.tree.map(lambda x, lanes=lanes: x[lanes], host)
        summary = build_summary(trial.trainer, mine, trial.history, wall, compile_s)
        summary |= {"resumes": trial.resumes, "batch": layout}
        if trial.out is not None:
            rundir.save_results(trial.out, trial.trainer, mine, trial.history, summary, curves[i])
        trial.summary = summary


def _since(start: float) -> float:
    return time.perf_counter() - start
