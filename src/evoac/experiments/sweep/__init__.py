"""`evoac sweep`: many runs (configurations x seed blocks) on this machine or on a Ray cluster.

    spec        the spec (TOML, YAML or flags) and the `Trial`s it expands to
    executors   `run_group` (trials one after the other) and the local and Ray executors
    report      sweep.csv, best.md, figures
    tune        `--sampler tpe`: optuna's TPE and pruners, one trial at a time
    driver      `sweep`, `sweep_resume`: a spec into a sweep directory, and its report
    command     the `evoac sweep` command

A sweep directory holds sweep.json (the spec and its trials), trials/NAME (one run directory
per trial, as `evoac train --out` writes), and once every trial has finished sweep.csv, best.md
and figures/. A killed sweep continues with `sweep_resume` (`evoac sweep --resume DIR`): each
unfinished trial from its checkpoint, so that the results equal those of an uninterrupted
sweep; a finished sweep is left as it is.
"""

from __future__ import annotations

# Lazy, so that a worker process imports `executors` (and sets its CPU devices up) before
# anything here starts JAX.
_LAZY = {
    "DEFAULT_RANK_BY": "evoac.experiments.sweep.report",
    "EXECUTORS": "evoac.experiments.sweep.driver",
    "RANK_METRICS": "evoac.experiments.sweep.report",
    "SWEEP_FILE": "evoac.experiments.sweep.spec",
    "Trial": "evoac.experiments.sweep.spec",
    "expand": "evoac.experiments.sweep.spec",
    "finished_trial_dirs": "evoac.experiments.sweep.driver",
    "is_sweep_dir": "evoac.experiments.sweep.driver",
    "load_sweep": "evoac.experiments.sweep.driver",
    "read_spec": "evoac.experiments.sweep.spec",
    "write_report": "evoac.experiments.sweep.report",
    "write_sweep_report": "evoac.experiments.sweep.driver",
    "run_group": "evoac.experiments.sweep.executors",
    "spec_from_flags": "evoac.experiments.sweep.spec",
    "sweep": "evoac.experiments.sweep.driver",
    "sweep_resume": "evoac.experiments.sweep.driver",
    "trial_dir": "evoac.experiments.sweep.executors",
}
__all__ = sorted(_LAZY)


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'evoac.experiments.sweep' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
