"""Algorithm names -> config class, constructor, presets and default budget."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from evoac.a2c import A2C, A2CConfig
from evoac.config import apply_overrides, validate
from evoac.envs import EvoacError
from evoac.es import ES, ESConfig
from evoac.hybrids import EA2CConfig, EvolutionaryA2C, VanillaEA2C, VanillaEA2CConfig


@dataclass(frozen=True)
class AlgorithmEntry:
    name: str
    description: str
    config_cls: type
    build: Callable[..., Any]
    """`build(config, env, env_params, horizon) -> algorithm` with init / step / policy_params."""
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Named field overrides; `paper` holds the paper's settings."""
    default_max_episodes: int = 1000
    preset_descriptions: dict[str, str] = field(default_factory=dict)
    generational: bool = False
    """One iteration is one ES generation: curves.csv gets a `generation` column."""


ALGORITHMS: dict[str, AlgorithmEntry] = {}


def register(entry: AlgorithmEntry) -> AlgorithmEntry:
    ALGORITHMS[entry.name] = entry
    return entry


register(
    AlgorithmEntry(
        name="a2c",
        description="episodic advantage actor-critic with Monte-Carlo returns (paper 2.1)",
        config_cls=A2CConfig,
        build=A2C,
        presets={"paper": {}, "tuned": {"critic_lr": 0.03}},
        preset_descriptions={
            "paper": "critic 10 ReLU units, gamma 0.99, Adam 0.01, 1 episode/update",
            "tuned": "critic Adam 0.03 (scripts/sweeps/a2c.md)",
        },
        default_max_episodes=1000,
    )
)
register(
    AlgorithmEntry(
        name="es",
        description="evolution strategy, reward-weighted combination of noises (paper 2.2)",
        config_cls=ESConfig,
        build=ES,
        presets={
            "paper": {"selection": "weighted"},
            "tuned": {"selection": "weighted", "learning_rate": 0.03},
        },
        preset_descriptions={
            "paper": "population 50, std 0.1, lr 0.001, z-scored returns",
            "tuned": "lr 0.03 (scripts/sweeps/es.md)",
        },
        default_max_episodes=5000,
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="es-best",
        description="evolution strategy, best candidate becomes the parent (paper 2.2)",
        config_cls=ESConfig,
        build=ES,
        presets={
            "paper": {"selection": "best"},
            "tuned": {"selection": "best", "noise_std": 0.3, "population_size": 20},
        },
        preset_descriptions={
            "paper": "population 50, std 0.1, best candidate kept",
            "tuned": "population 20, std 0.3 (scripts/sweeps/es-best.md)",
        },
        default_max_episodes=5000,
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="vanilla-ea2c",
        description="vanilla E-A2C: one ES update, then one A2C update, each iteration (paper 3.1)",
        config_cls=VanillaEA2CConfig,
        build=VanillaEA2C,
        presets={"paper": {"es_update": "weighted"}},
        preset_descriptions={
            "paper": "ES population 50, std 0.1, lr 0.001 (weighted), then A2C on 1 episode"
        },
        default_max_episodes=10000,
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="ea2c",
        description="evolutionary A2C: a population of A2C learners, best one spawns (paper 3.2)",
        config_cls=EA2CConfig,
        build=EvolutionaryA2C,
        presets={"paper": {"population_size": 50, "noise_std": 0.1, "a2c_episodes": 5}},
        preset_descriptions={
            "paper": "50 learners x 5 A2C episodes, best by mean return, noise std 0.1 on actors"
        },
        default_max_episodes=5000,
        generational=True,
    )
)


def get_entry(algo: str) -> AlgorithmEntry:
    if algo not in ALGORITHMS:
        raise EvoacError(f"unknown algorithm {algo!r}; valid algorithms: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[algo]


def build_config(algo: str, preset: str = "paper", overrides: dict[str, Any] | None = None) -> Any:
    """The config of `algo` under `preset`, with `overrides` (strings are parsed) applied."""
    entry = get_entry(algo)
    if preset not in entry.presets:
        raise EvoacError(
            f"unknown preset {preset!r} for {algo}; valid presets: {', '.join(entry.presets)}"
        )
    config = apply_overrides(entry.config_cls(), entry.presets[preset])
    return validate(apply_overrides(config, overrides or {}))
