"""Tuning: a sweep whose points optuna's TPE sampler draws one at a time from the results so
far, with a pruner that ends weak trials at an evaluation mark, as rl-zoo's tuner does.

A spec with `sampler = "tpe"` tunes: every (algorithm, env, preset) of each study is one optuna
study of `sample` trials over its `ranges` (floats, or ints where the config field is an int)
and its `grid` fields (choices), each trial one compiled run on the study's seeds (held-out
seeds: `seed = 1000`). The objective, maximised, is `objective`: `final_return`, the mean over
seeds of the last evaluation's return, or `mean_eval_return`, the mean over seeds and
evaluations (which rewards learning early). `pruner` `median` (optuna's MedianPruner) or
`halving` (SuccessiveHalvingPruner) reads the mean over seeds of each evaluation as the
trial's intermediate value, the k-th evaluation being step k.

Trials run one after another in this process. Trial i's point is drawn by a fresh TPE sampler
seeded `sample_seed + i` from the record of the earlier trials (sweep.json), and the pruner
reads the same record, so that a killed and resumed tuning asks the same points and prunes the
same trials as an uninterrupted one.
"""

from __future__ import annotations

import csv
import io
import json
import math
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from evoac.errors import EvoacError
from evoac.experiments.sweep.executors import trial_dir
from evoac.experiments.sweep.spec import OBJECTIVES, SWEEP_FILE, Trial, studies, trial_name
from evoac.runner import atomic_write, prepare_out_dir

STARTUP_TRIALS = 4
"""Trials TPE draws at random before it models the results (and the median pruner's
warm-up: it prunes nothing until this many trials have finished)."""
COMPLETE, PRUNED, RUNNING = "complete", "pruned", "running"


def _optuna():  # noqa: ANN202 - the optuna module
    try:
        import optuna
    except ImportError:
        raise EvoacError(
            "sampler=tpe needs optuna: pip install 'evoac[tune]' (in a clone: "
            "pip install -e '.[tune]')"
        ) from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


class Group:
    """One optuna study: an (algorithm, env, preset) of a spec's study, its search space and
    the run settings its trials share."""

    def __init__(self, study: Mapping[str, Any], algo: str, env: str, preset: str):
        from evoac.algorithms.registry import get_entry
        from evoac.experiments.sweep.spec import run_keys, seed_list

        self.algo, self.env, self.preset = algo, env, preset
        self.key = f"{algo}/{env}/{preset}"
        self.trials = int(study["sample"])
        self.fixed = dict(study["set"])
        self.run = {k: study[k] for k in run_keys() if k in study}
        self.seeds = tuple(seed_list(study))
        hints = typing.get_type_hints(get_entry(algo).config_cls)
        self.ranges = {
            field: bounds | {"int": hints.get(field) is int}
            for field, bounds in study.get("ranges", {}).items()
        }
        self.choices = {field: list(values) for field, values in study["grid"].items()}

    def distributions(self) -> dict:
        """optuna's distributions: a range is an Int- or FloatDistribution, a grid field a
        CategoricalDistribution over its values as JSON (optuna's choices are scalars)."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        space: dict[str, Any] = {}
        for field, bounds in self.ranges.items():
            if bounds["int"]:
                low, high = math.ceil(bounds["low"]), math.floor(bounds["high"])
                space[field] = IntDistribution(low, high, log=bounds["log"])
            else:
                space[field] = FloatDistribution(bounds["low"], bounds["high"], log=bounds["log"])
        for field, values in self.choices.items():
            space[field] = CategoricalDistribution([json.dumps(v) for v in values])
        return space

    def point(self, params: Mapping[str, Any]) -> dict:
        """A trial's overrides from optuna's params (choices decoded)."""
        point = {f: json.loads(params[f]) if f in self.choices else params[f] for f in params}
        return {f: float(f"{v:.4g}") if isinstance(v, float) else v for f, v in point.items()}

    def trial(self, index: int, point: Mapping[str, Any]) -> Trial:
        name = trial_name(index, self.algo, self.env, self.preset, dict(point), "")
        overrides = self.fixed | dict(point)
        return Trial(name, self.algo, self.env, self.preset, self.seeds, overrides, point, self.run)

    def probe(self) -> Trial:
        """A trial at the space's lows and first choices: configured before anything runs, so
        that a bad field or budget is refused at once."""
        point: dict[str, Any] = {}
        for field, bounds in self.ranges.items():
            point[field] = math.ceil(bounds["low"]) if bounds["int"] else bounds["low"]
        point |= {field: values[0] for field, values in self.choices.items()}
        return self.trial(0, point)


def groups(spec: Mapping[str, Any]) -> list[Group]:
    """The optuna studies of a checked tuning spec, each probed (`Group.probe`)."""
    from evoac.algorithms.registry import get_entry, resolve_preset
    from evoac.config import FieldError
    from evoac.envs import get_env_spec
    from evoac.runner import Trainer

    found = []
    for i, study in enumerate(studies(spec)):
        if not study["sample"]:
            where = "sweep spec" if "study" not in spec else f"study {i + 1}"
            raise EvoacError(f"{where}: sampler=tpe needs sample=N >= 1 trials (--sample)")
        if not study.get("ranges") and not study["grid"]:
            raise EvoacError("sampler=tpe needs a space to search: ranges (--range) or grid")
        for algo in study["algo"]:
            get_entry(algo)
            for env in study["env"]:
                get_env_spec(env)
                for asked in study["preset"]:
                    group = Group(study, algo, env, resolve_preset(algo, asked, env))
                    try:
                        Trainer(*group.probe().configure())
                    except FieldError as err:
                        raise EvoacError(f"{algo} on {env} ({group.preset}): {err}") from None
                    found.append(group)
    return found


def intermediate_values(history: Any) -> dict[int, float]:
    """Evaluation k (1-based) -> the mean over seeds of each seed's k-th evaluation return,
    for the k every seed has reached."""
    import numpy as np

    columns = history.columns
    evaluated = ~np.isnan(columns["eval_return_mean"])
    seeds, values = columns["seed"][evaluated], columns["eval_return_mean"][evaluated]
    per_seed = [values[seeds == seed] for seed in np.unique(seeds)]
    if not per_seed:
        return {}
    marks = min(len(v) for v in per_seed)
    return {k + 1: float(np.mean([v[k] for v in per_seed])) for k in range(marks)}


def _curves_history(run_dir: Path) -> Any:
    """The seeds' evaluations in a run directory's curves.csv, as a history."""
    from evoac.runner import History

    with open(run_dir / "curves.csv", newline="") as handle:
        rows = [
            {"seed": int(row["seed"]), "eval_return_mean": float(row["eval_return_mean"] or "nan")}
            for row in csv.DictReader(handle)
        ]
    return History.from_rows(rows)


def objective_value(objective: str, values: Mapping[int, float], summary: Mapping) -> float:
    if objective == "mean_eval_return":
        return float(sum(values.values()) / len(values)) if values else float("nan")
    finals = [s["final_eval_return"] for s in summary["per_seed"]]
    finals = [f for f in finals if f is not None]
    return float(sum(finals) / len(finals)) if finals else float("nan")


class Tuning:
    """A tuning sweep's record (sweep.json: the spec, the trials asked so far and their states)
    and the loop that asks, runs and tells them."""

    def __init__(self, sweep_dir: Path, record: dict, echo: Callable[[str], None]):
        self.dir, self.record, self.echo = sweep_dir, record, echo
        self.record.setdefault("tuning", {})
        self.spec = record["spec"]
        self.optuna = _optuna()

    def save(self) -> None:
        atomic_write(self.dir / SWEEP_FILE, json.dumps(self.record, indent=2))

    def _study(self, group: Group, seed: int, before: int) -> Any:
        """A fresh optuna study holding this group's finished trials among the first `before`."""
        optuna = self.optuna
        sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=STARTUP_TRIALS)
        pruner = {
            "none": optuna.pruners.NopPruner(),
            "median": optuna.pruners.MedianPruner(n_startup_trials=STARTUP_TRIALS),
            "halving": optuna.pruners.SuccessiveHalvingPruner(),
        }[self.spec.get("pruner", "none")]
        study = optuna.create_study(direction="maximize", sampler=sampler, pruner=pruner)
        space = group.distributions()
        state = {COMPLETE: optuna.trial.TrialState.COMPLETE, PRUNED: optuna.trial.TrialState.PRUNED}
        for record in self.record["trials"][:before]:
            told = self.record["tuning"][record["name"]]
            if told["group"] != group.key or told["state"] not in state:
                continue
            value = told["value"] if told["state"] == COMPLETE else None
            if value is not None and math.isnan(value):
                value, told_state = None, optuna.trial.TrialState.FAIL
            else:
                told_state = state[told["state"]]
            study.add_trial(
                optuna.trial.create_trial(
                    params=told["params"],
                    distributions=space,
                    value=value,
                    intermediate_values={int(k): v for k, v in told["intermediate"].items()},
                    state=told_state,
                )
            )
        return study

    def run(self) -> None:
        index = 0
        for group in groups(self.spec):
            for number in range(group.trials):
                self._run_trial(group, index, number)
                index += 1

    def _run_trial(self, group: Group, index: int, number: int) -> None:
        from evoac.runner import train

        trials = self.record["trials"]
        if index < len(trials) and self.record["tuning"][trials[index]["name"]]["state"] != RUNNING:
            return
        seed = int(self.spec.get("sample_seed", 0)) + number
        study = self._study(group, seed, index)
        if index < len(trials):
            trial = Trial.from_record(trials[index])
            told = self.record["tuning"][trial.name]
            study.enqueue_trial(told["params"])  # a trial killed midway: its point again
            asked = study.ask(group.distributions())
        else:
            asked = study.ask(group.distributions())
            trial = group.trial(index, group.point(asked.params))
            trials.append(trial.to_record())
            self.record["tuning"][trial.name] = {
                "group": group.key,
                "params": asked.params,
                "state": RUNNING,
                "value": None,
                "intermediate": {},
            }
            self.save()
        told = self.record["tuning"][trial.name]
        reported: dict[int, float] = {}

        def prune(history: Any) -> bool:
            for mark, value in intermediate_values(history).items():
                if mark not in reported:
                    asked.report(value, mark)
                    reported[mark] = value
            return bool(reported) and asked.should_prune()

        run, config = trial.configure()
        out = trial_dir(self.dir, trial)
        summary = train(run, config, out, False, resume=True, stop_when=prune)
        objective = self.spec.get("objective", OBJECTIVES[0])
        values = intermediate_values(_curves_history(out))  # the whole run's, resumed or not
        told["intermediate"] = {str(k): v for k, v in values.items()}
        told["state"] = PRUNED if summary.get("stopped") else COMPLETE
        told["value"] = objective_value(objective, values, summary)
        self.save()
        shown = f"pruned at evaluation {len(values)}" if told["state"] == PRUNED else ""
        self.echo(f"  [{index + 1}] {trial.name}: {objective} {told['value']:.1f} {shown}".rstrip())


def run_tuning(sweep_dir: Path, record: dict, echo: Callable[[str], None]) -> dict[str, Path]:
    """Ask, run and tell every trial of the tuning in `sweep_dir` (continuing its record),
    then write its report."""
    Tuning(sweep_dir, record, echo).run()
    return write_tuning_report(sweep_dir, record)


TUNING_COLUMNS = ("trial", "study", "state", "objective", "evaluations")


def write_tuning_report(
    sweep_dir: Path, record: Mapping[str, Any], out: Path | None = None
) -> dict[str, Path]:
    """sweep.csv (a row per trial: its study, state, objective, point) and best.md (each
    study's trials ranked by the objective, pruned ones last), in `out` (the sweep's own
    directory if None)."""
    out = sweep_dir if out is None else Path(out)
    trials = [Trial.from_record(t) for t in record["trials"]]
    told = record["tuning"]
    fields = list(dict.fromkeys(f for t in trials for f in t.point))
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow([*TUNING_COLUMNS, *fields])
    for trial in trials:
        t = told[trial.name]
        marks = len(t["intermediate"])
        row = [trial.name, t["group"], t["state"], t["value"], marks]
        point = [json.dumps(trial.point[f]) if f in trial.point else "" for f in fields]
        writer.writerow(row + point)
    prepare_out_dir(out)
    paths = {"sweep.csv": out / "sweep.csv", "best.md": out / "best.md"}
    atomic_write(paths["sweep.csv"], buffer.getvalue())
    atomic_write(paths["best.md"], _best_markdown(trials, told, record["spec"]))
    return paths


def _best_markdown(trials: Sequence[Trial], told: Mapping[str, Any], spec: Mapping) -> str:
    objective = spec.get("objective", OBJECTIVES[0])
    lines = [
        f"# Tuning: TPE, pruner {spec.get('pruner', 'none')}, objective {objective}",
        "",
        "Each study's trials, best first (pruned trials last, by their last evaluation).",
    ]
    by_group: dict[str, list[Trial]] = {}
    for trial in trials:
        by_group.setdefault(told[trial.name]["group"], []).append(trial)

    def rank(trial: Trial) -> tuple:
        value = told[trial.name]["value"]
        known = value is not None and not math.isnan(value)
        return (told[trial.name]["state"] != COMPLETE, -value if known else math.inf)

    for key, members in by_group.items():
        seeds = members[0].seeds
        lines += ["", f"## {key} (seeds {seeds[0]}-{seeds[-1]})", ""]
        lines += [f"| rank | state | {objective} | evaluations | point |"]
        lines += ["|---:|---|---:|---:|---|"]
        for place, trial in enumerate(sorted(members, key=rank), start=1):
            t = told[trial.name]
            point = ", ".join(f"{k}={json.dumps(v)}" for k, v in trial.point.items())
            value = "–" if t["value"] is None else f"{t['value']:.2f}"
            marks = len(t["intermediate"])
            lines.append(f"| {place} | {t['state']} | {value} | {marks} | {point} |")
    return "\n".join(lines) + "\n"
