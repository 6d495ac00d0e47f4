"""A sweep's spec (a TOML or YAML file, or `evoac sweep`'s flags) and the trials it expands to.

A spec is a table of keys named as `evoac sweep`'s flags (`algo`, `env`, `preset`, `grid`,
`set`, `seeds`, `seed_block`, `max_episodes`, ...; `SPEC_KEYS`), plus any other `evoac train`
option by its field name (`eval_every`, `early_stop`, `devices`, ...). Its `study` list
holds tables with the same keys, each a sub-sweep over the keys it sets and the top level's
others (one grid per algorithm, say). A study expands to

    algorithms x environments x presets x (grid points, or `sample` random points) x seed blocks

trials; each trial is one compiled multi-seed run (`evoac.runner.train`) with its own run
directory. Every trial is configured and checked before anything is written.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import json
import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evoac.errors import EvoacError

LIST_KEYS = ("algo", "env", "preset")
"""Keys that take one name or a list of them."""
SPEC_KEYS = (
    *LIST_KEYS,
    "grid",
    "set",
    "sample",
    "sample_seed",
    "ranges",
    "seeds",
    "seed",
    "seed_block",
    "rank_by",
    "batch",
    "sampler",
    "pruner",
    "objective",
    "study",
)
"""A spec's own keys; the others are `RunConfig` fields (`RUN_KEYS`)."""
TOP_LEVEL_ONLY = ("rank_by", "batch", "sampler", "pruner", "objective", "study")
DEFAULTS = {"env": ["CartPole-v0"], "preset": ["default"], "grid": {}, "set": {}, "sample": 0}
FORMAT = "evoac-sweep/1"
SWEEP_FILE = "sweep.json"

SAMPLERS = ("random", "tpe")
PRUNERS = ("none", "median", "halving")
OBJECTIVES = ("final_return", "mean_eval_return")


def check_tuning(spec: Mapping[str, Any], where: str = "sweep spec") -> None:
    """One-line `EvoacError`s for a tuning spec's own keys, and for the keys it excludes."""
    sampler = spec.get("sampler", "random")
    if sampler not in SAMPLERS:
        raise EvoacError(f"{where}: sampler={sampler!r} is not allowed; expected random or tpe")
    pruner, objective = spec.get("pruner", "none"), spec.get("objective", OBJECTIVES[0])
    if sampler != "tpe":
        for key in ("pruner", "objective"):
            if key in spec:
                raise EvoacError(f"{where}: {key} is for sampler=tpe (--sampler tpe)")
        return
    if pruner not in PRUNERS:
        allowed = ", ".join(PRUNERS)
        raise EvoacError(f"{where}: pruner={pruner!r} is not allowed; expected {allowed}")
    if objective not in OBJECTIVES:
        raise EvoacError(
            f"{where}: objective={objective!r} is not allowed; expected {', '.join(OBJECTIVES)}"
        )
    if spec.get("batch"):
        raise EvoacError(f"{where}: sampler=tpe runs one trial at a time; drop batch (--batch)")
    if spec.get("seed_block"):
        raise EvoacError(f"{where}: sampler=tpe runs each trial on all seeds; drop seed_block")
    if importlib.util.find_spec("optuna") is None:
        raise EvoacError(
            "sampler=tpe needs optuna: pip install 'evoac[tune]' (in a clone: "
            "pip install -e '.[tune]')"
        )


def run_keys() -> tuple[str, ...]:
    """The `RunConfig` fields a spec may set by name (those a trial does not set itself)."""
    from evoac.runner import RunConfig

    own = ("algo", "env_id", "preset", "seed", "num_seeds", "seed_ids")
    return tuple(f.name for f in dataclasses.fields(RunConfig) if f.name not in own)


@dataclass(frozen=True)
class Trial:
    """One run of a sweep: `algo` on `env` under `preset` with `overrides` of the preset's
    fields, on `seeds`, with the other `RunConfig` settings `run`; `point` holds the
    overrides the sweep varies (its grid or sampled fields), `name` its run directory."""

    name: str
    algo: str
    env: str
    preset: str
    seeds: tuple[int, ...]
    overrides: Mapping[str, Any]
    point: Mapping[str, Any]
    run: Mapping[str, Any]

    def configure(self) -> tuple[Any, Any]:
        """`(RunConfig, algorithm config)` of the trial, validated (`evoac.api.configure`)."""
        from evoac.api import configure

        settings = dict(self.run) | {"env_id": self.env, "preset": self.preset}
        if self.seeds == tuple(range(self.seeds[0], self.seeds[0] + len(self.seeds))):
            settings |= {"seed": self.seeds[0], "num_seeds": len(self.seeds)}
        else:
            settings["num_seeds"] = list(self.seeds)
        return configure(self.algo, settings, dict(self.overrides))

    @property
    def batch_key(self) -> tuple:
        """Trials with equal keys differ only in their algorithm's fields: the ones a batched
        program could run together, when those fields keep array shapes."""
        return (self.algo, self.env, self.preset, self.seeds, json.dumps(self.run, sort_keys=True))

    def to_record(self) -> dict:
        return {k: list(v) if k == "seeds" else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> Trial:
        return cls(**{**record, "seeds": tuple(record["seeds"])})


def read_spec(path: Path) -> dict:
    """The spec in a `.toml` file (tomllib), or a `.yaml`/`.yml` one (needs pyyaml)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise EvoacError(
            f"sweep spec {str(path)!r} cannot be read: {err.strerror or err}"
        ) from None
    if path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise EvoacError(
                f"sweep spec {str(path)!r} is YAML, which needs pyyaml (pip install pyyaml, or "
                "the cluster extra); or write it as TOML"
            ) from None
        try:
            spec = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise EvoacError(
                f"sweep spec {str(path)!r} is not valid YAML: {_first_line(err)}"
            ) from None
    elif path.suffix == ".toml":
        try:
            spec = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise EvoacError(f"sweep spec {str(path)!r} is not valid TOML: {err}") from None
    else:
        raise EvoacError(f"sweep spec {str(path)!r}: expected a .toml, .yaml or .yml file")
    if not isinstance(spec, dict):
        raise EvoacError(f"sweep spec {str(path)!r} must be a table of keys")
    return spec


def _first_line(err: Exception) -> str:
    return " ".join(str(err).split())


def parse_values(text: str) -> list:
    """`--grid field=TEXT`'s values: `0.01,0.03` -> [0.01, 0.03], `tanh,relu` -> ["tanh",
    "relu"], `[32],[64,64]` -> [[32], [64, 64]] (JSON values, else comma-separated strings)."""
    try:
        values = json.loads(f"[{text}]")
    except json.JSONDecodeError:
        values = [part.strip() for part in text.split(",")]
    return [v for v in values if v != ""]


def parse_range(text: str) -> dict:
    """`--range field=LOW:HIGH[:log]` -> `{"low": LOW, "high": HIGH, "log": bool}`."""
    parts = text.split(":")
    try:
        if len(parts) in (2, 3) and (len(parts) == 2 or parts[2] in ("log", "linear")):
            return {"low": float(parts[0]), "high": float(parts[1]), "log": parts[-1] == "log"}
    except ValueError:
        pass
    raise EvoacError(f"--range {text!r} is not of the form LOW:HIGH or LOW:HIGH:log")


def check_spec(spec: Mapping[str, Any], where: str = "sweep spec", tuned: bool = False) -> dict:
    """The spec with its keys checked (one-line `EvoacError`s naming `where`) and the keys
    that take names as lists; the values are checked when the trials are configured."""
    allowed = (*SPEC_KEYS, *run_keys())
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise EvoacError(
            f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(allowed))}"
        )
    checked = dict(spec)
    if where == "sweep spec":
        tuned = checked.get("sampler") == "tpe"
        check_tuning(checked, where)
    for key in LIST_KEYS:
        if key in checked:
            names = checked[key]
            names = [names] if isinstance(names, str) else names
            if (
                not isinstance(names, list)
                or not names
                or not all(isinstance(n, str) for n in names)
            ):
                raise EvoacError(f"{where}: {key} must be a name or a non-empty list of names")
            checked[key] = list(names)
    for key in ("grid", "set", "ranges"):
        if key in checked and not isinstance(checked[key], dict):
            raise EvoacError(f"{where}: {key} must be a table of field = value(s)")
    for field, values in checked.get("grid", {}).items():
        if not isinstance(values, list) or not values:
            raise EvoacError(f"{where}: grid field {field!r} has no values; give a list of them")
    if "ranges" in checked:
        checked["ranges"] = {f: _range(where, f, b) for f, b in checked["ranges"].items()}
    sample = checked.get("sample", 0)
    if not isinstance(sample, int) or isinstance(sample, bool) or sample < 0:
        raise EvoacError(f"{where}: sample={sample!r} is out of range; expected an int >= 0")
    if sample and not checked.get("ranges") and not (tuned and checked.get("grid")):
        raise EvoacError(f"{where}: sample={sample} needs ranges to sample from (--range)")
    if checked.get("ranges") and not sample:
        raise EvoacError(f"{where}: ranges are sampled only with sample=N >= 1 (--sample)")
    if not isinstance(checked.get("batch", False), bool):
        batch = checked["batch"]
        raise EvoacError(f"{where}: batch={batch!r} is not allowed; expected true or false")
    block = checked.get("seed_block", 0)
    if not isinstance(block, int) or isinstance(block, bool) or block < 0:
        raise EvoacError(f"{where}: seed_block={block!r} is out of range; expected an int >= 0")
    if "study" in checked:
        studies = checked["study"]
        if where != "sweep spec" or not isinstance(studies, list) or not studies:
            raise EvoacError(f"{where}: study must be a non-empty list of tables (top level only)")
        checked["study"] = [
            check_spec(_as_table(s, f"study {i + 1}"), f"study {i + 1}", tuned)
            for i, s in enumerate(studies)
        ]
        for i, study in enumerate(checked["study"]):
            for key in TOP_LEVEL_ONLY:
                if key in study:
                    raise EvoacError(f"study {i + 1}: {key} belongs to the top level of the spec")
    return checked


def _as_table(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise EvoacError(f"{where} must be a table of keys")
    return value


def _range(where: str, field: str, bounds: Any) -> dict:
    if isinstance(bounds, list) and len(bounds) == 2:
        bounds = {"low": bounds[0], "high": bounds[1]}
    if not isinstance(bounds, dict) or set(bounds) - {"low", "high", "log"}:
        raise EvoacError(f"{where}: range of {field!r} must be [low, high] or {{low, high, log}}")
    low, high, log = bounds.get("low"), bounds.get("high"), bool(bounds.get("log", False))
    numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (low, high))
    if not numbers or not low < high or (log and low <= 0):
        raise EvoacError(
            f"{where}: range of {field!r} is [{low}, {high}]; expected numbers low < high "
            "(> 0 on a log scale)"
        )
    return {"low": float(low), "high": float(high), "log": log}


def studies(spec: Mapping[str, Any]) -> list[dict]:
    """Each study of the spec with the top level's keys filled in (one study without a list)."""
    top = {k: v for k, v in spec.items() if k not in TOP_LEVEL_ONLY}
    parts = spec.get("study") or [{}]
    merged = [DEFAULTS | top | part for part in parts]
    for i, study in enumerate(merged):
        if "algo" not in study:
            where = "sweep spec" if len(parts) == 1 else f"study {i + 1}"
            raise EvoacError(f"{where}: no algorithm; give algo (--algo NAME)")
    return merged


def seed_list(study: Mapping[str, Any]) -> list[int]:
    from evoac.runner import RunConfig

    seeds = study.get("seeds", RunConfig.num_seeds)
    if isinstance(seeds, list):
        return [int(s) for s in seeds]
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise EvoacError(f"--seeds={seeds!r} is out of range; expected >= 1 or a list of seeds")
    first = study.get("seed", 0)
    return list(range(first, first + seeds))


def _seed_blocks(study: Mapping[str, Any]) -> list[tuple[int, ...]]:
    seeds = seed_list(study)
    size = study.get("seed_block") or len(seeds)
    return [tuple(seeds[i : i + size]) for i in range(0, len(seeds), size)]


def _points(study: Mapping[str, Any], algo: str) -> list[dict]:
    """The grid's points, or `sample` points drawn from `ranges` (and the grid's values)."""
    grid = study["grid"]
    if not study["sample"]:
        return [
            dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())
        ]
    import numpy as np

    from evoac.algorithms.registry import get_entry

    hints = typing.get_type_hints(get_entry(algo).config_cls)
    rng = np.random.default_rng(study.get("sample_seed", 0))
    points = []
    for _ in range(study["sample"]):
        point = {field: values[rng.integers(len(values))] for field, values in grid.items()}
        for field, bounds in study["ranges"].items():
            low, high = bounds["low"], bounds["high"]
            if bounds["log"]:
                value = float(math.exp(rng.uniform(math.log(low), math.log(high))))
            else:
                value = float(rng.uniform(low, high))
            point[field] = round(value) if hints.get(field) is int else float(f"{value:.4g}")
        points.append(point)
    return points


def _path_safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=," else "_" for c in text)


def trial_name(index: int, algo: str, env: str, preset: str, point: dict, block: str) -> str:
    shown = ",".join(f"{k}={_shown(v)}" for k, v in point.items())
    parts = [f"{index:03d}", algo, env, preset, shown, block]
    return _path_safe("-".join(p for p in parts if p))[:120]


def _shown(value: Any) -> str:
    return "x".join(map(str, value)) if isinstance(value, list | tuple) else str(value)


def expand(spec: Mapping[str, Any]) -> list[Trial]:
    """Every trial of a checked spec (`check_spec`), each configured and checked (budgets,
    fields, values, seeds) as `evoac train` would: one-line `EvoacError`s, nothing run."""
    from evoac.algorithms.registry import get_entry, resolve_preset
    from evoac.config import FieldError
    from evoac.envs import get_env_spec
    from evoac.runner import Trainer

    trials: list[Trial] = []
    for study in studies(spec):
        run = {k: study[k] for k in run_keys() if k in study}
        blocks = _seed_blocks(study)
        for algo, env, asked in itertools.product(study["algo"], study["env"], study["preset"]):
            get_entry(algo)
            get_env_spec(env)
            preset = resolve_preset(algo, asked, env)  # names and tables show the real one
            for point in _points(study, algo):
                for block in blocks:
                    label = f"s{block[0]}-{block[-1]}" if len(blocks) > 1 else ""
                    name = trial_name(len(trials), algo, env, preset, point, label)
                    overrides = dict(study["set"]) | point
                    trial = Trial(name, algo, env, preset, block, overrides, point, run)
                    try:
                        Trainer(*trial.configure())  # budgets and seeds, as a run checks them
                    except FieldError as err:
                        raise EvoacError(f"{algo} on {env} ({preset}): {err}") from None
                    trials.append(trial)
    return trials


def spec_from_flags(
    algos: Sequence[str],
    grid: Sequence[str] = (),
    fixed: Sequence[str] = (),
    ranges: Sequence[str] = (),
    **keys: Any,
) -> dict:
    """A spec from `evoac sweep`'s flags: `--algo` (comma-separated or repeated), `--grid
    field=a,b,c`, `--set field=value`, `--range field=LOW:HIGH[:log]`; `keys` are the other
    spec keys (None: not given)."""
    from evoac.config import parse_set_args

    spec: dict[str, Any] = {k: v for k, v in keys.items() if v is not None}
    for key in LIST_KEYS[1:]:
        if key in spec:
            spec[key] = _names(spec[key])
    if algos:
        spec["algo"] = _names(algos)
    spec["grid"] = {}
    for item in grid:
        field, sep, text = item.partition("=")
        if not sep or not field.strip():
            raise EvoacError(f"--grid {item!r} is not of the form field=a,b,c")
        values = parse_values(text)
        if not values:
            raise EvoacError(f"--grid {field.strip()} has no values; give field=a,b,c")
        spec["grid"][field.strip()] = values
    spec["set"] = parse_set_args(list(fixed))
    spec["ranges"] = {}
    for item in ranges:
        field, sep, text = item.partition("=")
        if not sep or not field.strip():
            raise EvoacError(f"--range {item!r} is not of the form field=LOW:HIGH[:log]")
        spec["ranges"][field.strip()] = parse_range(text)
    return {k: v for k, v in spec.items() if v != {}}


def _names(values: str | Sequence[str]) -> list[str]:
    items = [values] if isinstance(values, str) else list(values)
    return [n.strip() for item in items for n in item.split(",") if n.strip()]
