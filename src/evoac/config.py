"""Typed, documented, validated configuration fields shared by every algorithm.

A config is a frozen dataclass whose fields are declared with `option(...)`: the help text
becomes `--help`, and the bounds and choices are checked by `validate` before anything runs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable
from typing import Any

from evoac.errors import EvoacError


class FieldError(EvoacError):
    """A bad value of one config field, worded so that each caller names fields its own way.

    `str(err)` names them as the config does (`num_seeds=0 is out of range; expected >= 1`);
    `err.named(name_of, show)` names them as `name_of(config_cls, field)` does and shows the
    value with `show` (the CLI: `--seeds=0 is out of range; expected >= 1`). `problem` may
    mention other fields of `config_cls` as `{field}`; they are named the same way.
    """

    def __init__(self, config_cls: type, field: str, value: Any, problem: str) -> None:
        self.config_cls, self.field, self.value, self.problem = config_cls, field, value, problem
        super().__init__(self.named(lambda _cls, name: name))

    def named(self, name_of: Callable[[type, str], str], show: Callable[[Any], str] = repr) -> str:
        """The message with every field named by `name_of` and the value shown by `show`."""
        problem = self.problem
        for other in dataclasses.fields(self.config_cls):
            problem = problem.replace(f"{{{other.name}}}", name_of(self.config_cls, other.name))
        return f"{name_of(self.config_cls, self.field)}={show(self.value)} {problem}"


def option(
    default: Any,
    help: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    batchable: bool = False,
) -> Any:
    """A config field with its documentation and its allowed range or choices.

    `low` is inclusive unless `low_open` (then the value must be strictly greater).
    `batchable`: a number that changes no shape and no Python control flow of the algorithm,
    so trials that differ only in such fields train as one program (`runner.batched`).
    """
    metadata = {
        "help": help,
        "low": low,
        "high": high,
        "low_open": low_open,
        "choices": choices,
        "batchable": batchable,
    }
    if isinstance(default, list | dict):
        raise TypeError("use tuples for sequence defaults so configs stay hashable")
    return dataclasses.field(default=default, metadata=metadata)


def field_help(config_cls: type) -> list[tuple[str, str, Any, tuple[Any, ...] | None]]:
    """`(name, help, default, choices)` for every field of a config class."""
    return [
        (f.name, f.metadata.get("help", ""), f.default, f.metadata.get("choices"))
        for f in dataclasses.fields(config_cls)
    ]


def _allowed(meta: dict) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(map(str, meta["choices"]))
    low, high = meta.get("low"), meta.get("high")
    parts = []
    if low is not None:
        parts.append(f"{'>' if meta.get('low_open') else '>='} {low}")
    if high is not None:
        parts.append(f"<= {high}")
    return " and ".join(parts)


def _check_value(config_cls: type, name: str, value: Any, meta: dict) -> None:
    many = isinstance(value, tuple)
    for v in value if many else (value,):
        item = f"holds {v!r}, which is " if many else "is "
        each = "each " if many else ""
        if meta.get("choices") and v not in meta["choices"]:
            raise FieldError(
                config_cls, name, value, f"{item}not allowed; expected {each}{_allowed(meta)}"
            )
        if isinstance(v, bool) or not isinstance(v, int | float):
            continue
        low, high = meta.get("low"), meta.get("high")
        too_low = low is not None and (v <= low if meta.get("low_open") else v < low)
        too_high = high is not None and v > high
        if too_low or too_high or not math.isfinite(v):
            allowed = _allowed(meta) or "a finite number"
            raise FieldError(
                config_cls, name, value, f"{item}out of range; expected {each}{allowed}"
            )


def check_field(config_cls: type, name: str, value: Any) -> None:
    """Raise a one-line `FieldError` unless `value` is in field `name`'s range or choices."""
    (field,) = (f for f in dataclasses.fields(config_cls) if f.name == name)
    _check_value(config_cls, name, value, field.metadata)


def _matches(value: Any, hint: Any) -> bool:
    """Whether `value` has the declared type `hint` (ints are accepted for floats)."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return True
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if hint is type(None):
        return value is None
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(args) == len(value) and all(map(_matches, value, args))
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, arg) for arg in typing.get_args(hint))
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return isinstance(value, hint)
    return True  # a type this checker does not know: accept


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def validate(config: Any) -> Any:
    """Check every field of `config` against its declared type, range and choices; return it."""
    try:
        hints = typing.get_type_hints(type(config))
    except (NameError, TypeError):
        hints = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        hint = hints.get(f.name, Any)
        if not _matches(value, hint):
            raise FieldError(type(config), f.name, value, f"is not a valid {_type_name(hint)}")
        if dataclasses.is_dataclass(value):
            validate(value)
        else:
            _check_value(type(config), f.name, value, f.metadata)
    return config


def _field_type(config_cls: type, name: str) -> Any:
    return typing.get_type_hints(config_cls)[name]


def _coerce(config_cls: type, name: str, text: str, hint: Any) -> Any:
    """Parse the text of `--set name=text` into the field's declared type."""
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            lowered = text.strip().lower()
            if lowered in ("true", "1", "yes", "on"):
                return True
            if lowered in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if hint is int:
            return int(text)
        if hint is float:
            return float(text)
        if hint is str:
            return text
        if origin is tuple:
            (item_type, *_) = typing.get_args(hint)
            raw = json.loads(text) if text.strip().startswith("[") else text.split(",")
            if isinstance(raw, int | float):
                raw = [raw]
            items = [str(x).strip() for x in raw if str(x).strip() != ""]
            return tuple(item_type(x) for x in items)
        if origin in (typing.Union, types.UnionType):
            for arg in typing.get_args(hint):
                if arg is type(None) and text.lower() in ("none", "null"):
                    return None
            for arg in typing.get_args(hint):
                if arg is not type(None):
                    return _coerce(config_cls, name, text, arg)
    except (ValueError, TypeError, json.JSONDecodeError):
        pass
    raise FieldError(config_cls, name, text, f"is not a valid {_type_name(hint)}")


def apply_overrides(config: Any, overrides: dict[str, Any]) -> Any:
    """Return `config` with `overrides` applied; string values are parsed to the field type."""
    names = {f.name for f in dataclasses.fields(config)}
    updates = {}
    for name, value in overrides.items():
        if name not in names:
            raise FieldError(
                type(config),
                name,
                value,
                f"is not a field of {type(config).__name__}; valid fields: "
                f"{', '.join(sorted(names))}",
            )
        hint = _field_type(type(config), name)
        if isinstance(value, str) and hint is not str:
            value = _coerce(type(config), name, value, hint)
        elif isinstance(value, list):
            value = tuple(value)
        updates[name] = value
    return validate(dataclasses.replace(config, **updates))


def parse_set_args(items: list[str]) -> dict[str, str]:
    """`["gamma=0.9", "actor_lr=1e-3"]` -> `{"gamma": "0.9", "actor_lr": "1e-3"}`."""
    parsed = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise EvoacError(f"--set {item!r} is not of the form field=value")
        parsed[name.strip()] = value.strip()
    return parsed


def to_dict(config: Any) -> dict[str, Any]:
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }


def from_dict(config_cls: type, data: Any) -> Any:
    """Rebuild a config written by `to_dict` (lists back to tuples, nested configs too).

    Unknown or missing fields and bad values raise a one-line `EvoacError`.
    """
    if not isinstance(data, dict):
        raise EvoacError(f"{config_cls.__name__} must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(config_cls)
    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise EvoacError(
            f"unknown field {unknown[0]!r} for {config_cls.__name__}; "
            f"valid fields: {', '.join(sorted(names))}"
        )
    values = {}
    for name, value in data.items():
        hint = hints[name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        values[name] = value
    try:
        config = config_cls(**values)
    except TypeError as err:
        raise EvoacError(f"{config_cls.__name__}: {err}") from None
    return validate(config)
