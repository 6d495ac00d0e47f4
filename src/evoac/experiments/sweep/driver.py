"""Running a sweep: `sweep` (a spec into a sweep directory), `sweep_resume`, `load_sweep`."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evoac.errors import EvoacError
from evoac.experiments.sweep.executors import (
    TRIALS_DIR,
    connect_ray,
    plan_groups,
    run_local,
    run_ray,
    trial_dir,
)
from evoac.experiments.sweep.report import DEFAULT_RANK_BY, check_rank_by, write_report
from evoac.experiments.sweep.spec import FORMAT, SWEEP_FILE, Trial, check_spec, expand
from evoac.runner import atomic_write, prepare_out_dir

EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class _Executor:
    """How a sweep's trials run (not part of the sweep: a resume may run them otherwise)."""

    kind: str
    workers: int
    ray_address: str | None
    cpus_per_trial: int

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise EvoacError(f"--executor {self.kind!r} is not allowed; expected local or ray")
        for flag, value in (("--workers", self.workers), ("--cpus-per-trial", self.cpus_per_trial)):
            if value < 1:
                raise EvoacError(f"{flag}={value} is out of range; expected >= 1")


def sweep(
    spec: Mapping[str, Any],
    out: str | Path,
    *,
    executor: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    cpus_per_trial: int = 1,
    echo: Callable[[str], None] = print,
) -> dict[str, Path]:
    """Run every trial of `spec` (`spec.check_spec`'s keys) into the sweep directory `out`,
    then write its report; return the report's paths.

    An `out` holding this same sweep continues it (a finished one is left as it is); one
    holding anything else is refused. `executor` local runs the trials here (`workers` 1) or
    in `workers` processes with a share of the cores each; ray runs one task per trial on
    the cluster at `ray_address` (`cpus_per_trial` CPUs and JAX devices each). Everything is
    checked, and Ray reached, before anything is written.
    """
    how = _Executor(executor, workers, ray_address, cpus_per_trial)
    spec = check_spec(spec)
    if spec.get("sampler") == "tpe":
        return _tune(spec, Path(out), how, echo)
    rank_by = check_rank_by(spec.get("rank_by", DEFAULT_RANK_BY))
    trials = expand(spec)
    plan_groups(trials, spec.get("batch", False))  # a batch that cannot be: refused now
    out = Path(out)
    record = {"format": FORMAT, "spec": spec, "trials": [t.to_record() for t in trials]}
    if (out / SWEEP_FILE).is_file():
        if _read_record(out)["trials"] != json.loads(json.dumps(record["trials"])):
            raise EvoacError(
                f"--out {str(out)!r} holds another sweep; continue it with evoac sweep "
                f"--resume {out}, or give another --out"
            )
        return _run(out, trials, rank_by, how, echo, batch=spec.get("batch", False))
    if out.is_file() or (out.is_dir() and any(out.iterdir())):
        raise EvoacError(f"--out {str(out)!r} exists and holds no sweep; give a new directory")
    ray = connect_ray(ray_address) if executor == "ray" else None
    prepare_out_dir(out)
    prepare_out_dir(out / TRIALS_DIR)
    atomic_write(out / SWEEP_FILE, json.dumps(record, indent=2))
    return _run(out, trials, rank_by, how, echo, ray, batch=spec.get("batch", False))


def sweep_resume(
    sweep_dir: str | Path,
    *,
    executor: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    cpus_per_trial: int = 1,
    echo: Callable[[str], None] = print,
) -> dict[str, Path]:
    """Finish the sweep in `sweep_dir` (its spec and trials from sweep.json), as `sweep`."""
    how = _Executor(executor, workers, ray_address, cpus_per_trial)
    sweep_dir = Path(sweep_dir)
    record = _read_record(sweep_dir, "--resume")
    if record["spec"].get("sampler") == "tpe":
        return _tune(record["spec"], sweep_dir, how, echo, record)
    trials = [Trial.from_record(t) for t in record["trials"]]
    rank_by = record["spec"].get("rank_by", DEFAULT_RANK_BY)
    return _run(sweep_dir, trials, rank_by, how, echo, batch=record["spec"].get("batch", False))


def _tune(
    spec: dict,
    out: Path,
    how: _Executor,
    echo: Callable[[str], None],
    record: dict | None = None,
) -> dict[str, Path]:
    """A tuning sweep (`tune`): new in `out`, or continued from its record."""
    from evoac.experiments.sweep.tune import groups, run_tuning

    if how.kind != "local" or how.workers != 1:
        raise EvoacError(
            "--sampler tpe runs its trials one after another here; drop --executor and --workers"
        )
    groups(spec)  # every study's space probed before anything is written
    if record is None and (out / SWEEP_FILE).is_file():
        record = _read_record(out)
        if record["spec"] != json.loads(json.dumps(spec)):
            raise EvoacError(
                f"--out {str(out)!r} holds another sweep; continue it with evoac sweep "
                f"--resume {out}, or give another --out"
            )
    if record is None:
        if out.is_file() or (out.is_dir() and any(out.iterdir())):
            raise EvoacError(f"--out {str(out)!r} exists and holds no sweep; give a new directory")
        prepare_out_dir(out)
        prepare_out_dir(out / TRIALS_DIR)
        record = {"format": FORMAT, "spec": spec, "trials": [], "tuning": {}}
        atomic_write(out / SWEEP_FILE, json.dumps(record, indent=2))
    echo(f"tuning {out}: TPE, {len(record['trials'])} trials asked so far")
    return run_tuning(out, record, echo)


def load_sweep(sweep_dir: str | Path) -> tuple[list[Trial], str]:
    """The trials and the rank metric of the sweep in `sweep_dir`."""
    record = _read_record(Path(sweep_dir), "sweep directory")
    return [Trial.from_record(t) for t in record["trials"]], record["spec"].get(
        "rank_by", DEFAULT_RANK_BY
    )


def write_sweep_report(sweep_dir: str | Path, out: str | Path) -> dict[str, Path]:
    """The report of the sweep in `sweep_dir` (a grid's or a tuning's) written again into `out`."""
    record = _read_record(Path(sweep_dir), "sweep directory")
    if record["spec"].get("sampler") == "tpe":
        from evoac.experiments.sweep.tune import write_tuning_report

        return write_tuning_report(Path(sweep_dir), record, Path(out))
    trials, rank_by = load_sweep(sweep_dir)
    return write_report(trials, Path(sweep_dir), Path(out), rank_by)


def finished_trial_dirs(sweep_dir: str | Path) -> list[Path]:
    """The run directories of the sweep's finished trials, in the sweep's order."""
    trials, _ = load_sweep(sweep_dir)
    done = [trial_dir(Path(sweep_dir), t) for t in trials]
    return [path for path in done if (path / "summary.json").is_file()]


def is_sweep_dir(path: str | Path) -> bool:
    return (Path(path) / SWEEP_FILE).is_file()


def _read_record(sweep_dir: Path, label: str = "--out") -> dict:
    path = sweep_dir / SWEEP_FILE
    if not path.is_file():
        raise EvoacError(f"{label} {str(sweep_dir)!r} is not a sweep directory (no {SWEEP_FILE})")
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EvoacError(f"{label} {str(sweep_dir)!r}: {SWEEP_FILE} is corrupt ({err})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise EvoacError(f"{label} {str(sweep_dir)!r}: {SWEEP_FILE} is not a {FORMAT} record")
    return record


def _run(
    sweep_dir: Path,
    trials: list[Trial],
    rank_by: str,
    how: _Executor,
    echo: Callable[[str], None],
    ray: Any = None,
    *,
    batch: bool = False,
) -> dict[str, Path]:
    """Train the trials without summary.json, then report (unless it is there already);
    `batch`: the trials of one batch key as one program."""
    pending = [t for t in trials if not (trial_dir(sweep_dir, t) / "summary.json").is_file()]
    names = {"sweep.csv": sweep_dir / "sweep.csv", "best.md": sweep_dir / "best.md"}
    if not pending and all(path.is_file() for path in names.values()):
        echo(f"{sweep_dir}: the sweep is already finished; nothing to do")
        return names
    if pending:
        if how.kind == "ray" and ray is None:
            ray = connect_ray(how.ray_address)
        done = len(trials) - len(pending)
        echo(f"sweep {sweep_dir}: {len(pending)} of {len(trials)} trials to run ({how.kind})")
        start = time.perf_counter()

        def on_done(group: list[Trial]) -> None:
            nonlocal done
            for trial in group:
                done += 1
                echo(f"  [{done}/{len(trials)}] {trial.name} ({time.perf_counter() - start:.0f} s)")

        groups = plan_groups(pending, batch)
        if how.kind == "ray":
            run_ray(groups, sweep_dir, ray, how.cpus_per_trial, on_done)
        else:
            run_local(groups, sweep_dir, how.workers, on_done)
    return write_report(trials, sweep_dir, sweep_dir, rank_by)
