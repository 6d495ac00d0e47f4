"""Presets as data: one TOML file per algorithm, `presets/ALGO.toml`.

A preset is a name; its values may differ per env. Each of its entries gives the config
fields it sets, where they come from and the run's default budget:

    [PRESET."ENV"]             # ENV: an env id, a prefix ending in `*` (`brax/*`), or `*` (any)
    source = "..."             # the paper's section, an rl-zoo file @ commit, a sweep
    values = {field = value}   # config fields (arrays become tuples)
    extends = "ALGO.PRESET"    # optional: that preset's entry for the same env, then `values`
    also = ["CartPole-v0"]     # optional: other env ids this entry serves
    max_steps = 100000         # optional default budget in env steps (or max_episodes, where the
                               # paper counts episodes); else the file's top-level `budget`

    [defaults]                 # the preset a run naming none gets, by env (the same keys)

An env is matched by its id (a `gymnasium/ID` env as `ID`), then the longest `prefix*` key, then
`*`. A preset with no entry for an env is refused there in one line naming the envs it covers.
An algorithm registered without a file (your own, `AlgorithmEntry(preset_path=None)` and none
in this folder) has one preset, `paper`: its config's defaults, 1,000 episodes.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evoac.errors import EvoacError

PRESET_DIR = Path(__file__).parent
ANY_ENV = "*"


@dataclass(frozen=True)
class PresetEntry:
    """One preset's settings on the envs `envs` (keys as in the data file)."""

    preset: str
    envs: tuple[str, ...]
    source: str
    values: dict[str, Any] = field(default_factory=dict)
    own_values: dict[str, Any] = field(default_factory=dict)
    """The entry's own `values`, without what it extends (what its description shows)."""
    extends: str | None = None
    max_episodes: int = 0
    max_steps: int = 0

    def describe(self) -> str:
        """The values, then the source: what `evoac list` shows for this entry."""
        shown = ", ".join(f"{name}={_shown(value)}" for name, value in self.own_values.items())
        base = f"{self.extends} + " if self.extends else ""
        values = f"{base}{shown}" if shown else (self.extends or "the config's defaults")
        return f"{values}; budget {budget_text(self.max_episodes, self.max_steps)} ({self.source})"


def budget_text(max_episodes: int, max_steps: int) -> str:
    return f"{max_steps:,} steps" if max_steps else f"{max_episodes:,} episodes"


def _shown(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "x".join(map(str, value))
    return (
        repr(value)
        if isinstance(value, str)
        else f"{value:g}"
        if isinstance(value, float)
        else str(value)
    )


def task_id(env_id: str | None) -> str:
    """The id presets know `env_id` by: a `gymnasium/ID` env is the task `ID`."""
    return (env_id or "").removeprefix("gymnasium/")


def match_key(keys: Any, env_id: str | None) -> str | None:
    """The key of `keys` that serves `env_id`: its id, the longest `prefix*`, or `*`."""
    env_id = task_id(env_id)
    keys = list(keys)
    if env_id in keys:
        return env_id
    prefixes = [k for k in keys if k.endswith("*") and k != ANY_ENV and env_id.startswith(k[:-1])]
    if prefixes:
        return max(prefixes, key=len)
    return ANY_ENV if ANY_ENV in keys else None


@dataclass(frozen=True)
class PresetBook:
    """An algorithm's presets (`presets[name][env key]`) and which one each env defaults to."""

    algo: str
    presets: dict[str, dict[str, PresetEntry]]
    defaults: dict[str, str]

    def entry(self, preset: str, env_id: str | None) -> PresetEntry:
        """`preset`'s entry for `env_id` (None: the `*` entry); a one-line error if none."""
        entries = self.presets[preset]
        key = match_key(entries, env_id) if env_id else (ANY_ENV if ANY_ENV in entries else None)
        if key is None:
            covered = sorted({env for e in entries.values() for env in e.envs})
            where = f"env {task_id(env_id)!r}" if env_id else "no env (name one)"
            raise EvoacError(
                f"--preset {preset} of {self.algo} has no settings for {where}; it covers "
                f"{', '.join(covered)}"
            )
        return entries[key]

    def default_preset(self, env_id: str | None) -> str:
        return self.defaults[match_key(self.defaults, env_id) or ANY_ENV]


DEFAULTS_ONLY = {
    "budget": {"max_episodes": 1000},
    "paper": {"*": {"source": "the config's defaults"}},
}
"""The presets of an algorithm that has no file."""


@functools.cache
def load(algo: str, path: Path | None = None) -> PresetBook:
    """The presets of `algo` from `path` (default `presets/ALGO.toml`; extends resolved)."""
    path = path or PRESET_DIR / f"{algo}.toml"
    data = tomllib.loads(path.read_text()) if path.exists() else DEFAULTS_ONLY
    budget = data.get("budget", {})
    presets: dict[str, dict[str, PresetEntry]] = {}
    for name, by_env in data.items():
        if name in ("budget", "defaults"):
            continue
        presets[name] = {}
        for key, raw in by_env.items():
            unknown = set(raw) - {
                "source",
                "values",
                "extends",
                "also",
                "max_steps",
                "max_episodes",
            }
            if unknown or "source" not in raw:
                raise ValueError(f"{path}: [{name}.{key!r}] needs a source, knows no {unknown}")
            own = {
                k: tuple(v) if isinstance(v, list) else v for k, v in raw.get("values", {}).items()
            }
            values = dict(own)
            if "extends" in raw:
                other_algo, _, other = raw["extends"].partition(".")
                values = load(other_algo).entry(other, None if key == ANY_ENV else key).values | own
            has_budget = "max_steps" in raw or "max_episodes" in raw
            steps = raw.get("max_steps", 0 if has_budget else budget.get("max_steps", 0))
            episodes = raw.get("max_episodes", 0 if has_budget else budget.get("max_episodes", 0))
            entry = PresetEntry(
                preset=name,
                envs=(key, *raw.get("also", ())),
                source=raw["source"],
                values=values,
                own_values=own,
                extends=raw.get("extends"),
                max_episodes=episodes,
                max_steps=steps,
            )
            for env_key in entry.envs:
                presets[name][env_key] = entry
    defaults = dict(data.get("defaults", {}))
    defaults.setdefault(ANY_ENV, "paper" if "paper" in presets else next(iter(presets)))
    return PresetBook(algo, presets, defaults)
