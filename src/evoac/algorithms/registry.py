"""Algorithm names -> config class and constructor; presets and budgets are data
(`evoac/algorithms/presets/NAME.toml`, read by `evoac.algorithms.presets`).

A hybrid is a registration: a config class joining its settings and its learner's, and a
`hybrids.Composition` of the hybrid (Vanilla or Evolutionary) and the learner class.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from evoac.algorithms import presets
from evoac.algorithms.a2c import A2C, A2CConfig
from evoac.algorithms.es import ES, ESConfig
from evoac.algorithms.hybrids import (
    Composition,
    EvolutionaryHybrid,
    EvolutionarySettings,
    VanillaHybrid,
    VanillaSettings,
    learners_field,
)
from evoac.algorithms.ppo import PPO, PPOConfig
from evoac.algorithms.presets import PresetBook, PresetEntry
from evoac.config import apply_overrides, option, validate
from evoac.errors import EvoacError

# ---- the hybrids' configs: a hybrid's settings joined with its learner's ---------------------


@dataclass(frozen=True)
class VanillaEA2CConfig(VanillaSettings, A2CConfig):
    """The A2C settings, the ES settings, and how the two are chained."""


@dataclass(frozen=True)
class VanillaEPPOConfig(VanillaSettings, PPOConfig):
    """The PPO settings (actor and critic CleanRL's), the ES settings, and how the two are
    chained; the ES's step size is `es_learning_rate`, PPO's Adam's `learning_rate`."""

    es_fields: ClassVar[dict[str, str]] = {"learning_rate": "es_learning_rate"}
    actor_hidden: tuple[int, ...] = learners_field(PPOConfig, "actor_hidden")
    activation: str = learners_field(PPOConfig, "activation")
    learning_rate: float = learners_field(PPOConfig, "learning_rate")
    es_learning_rate: float = learners_field(ESConfig, "learning_rate")


@dataclass(frozen=True)
class EA2CConfig(EvolutionarySettings, A2CConfig):
    """The A2C settings of every member, and the population around them."""

    member_episodes_field: ClassVar[str] = "a2c_episodes"
    a2c_episodes: int = option(
        5, "A2C training episodes of every member per generation (paper: 5)", low=1
    )


@dataclass(frozen=True)
class EPPOConfig(EvolutionarySettings, PPOConfig):
    """The PPO settings of every member, and the population around them; a member trains for
    whole PPO iterations (rollouts), `ppo_updates` of them a generation."""

    ppo_updates: int = option(
        1, "PPO iterations (rollout + update epochs) of every member per generation", low=1
    )

    updates_per_iteration = property(lambda self: self.ppo_updates)  # for `for_run`

    def member_updates(self, episodes_per_update: int) -> int:
        return self.ppo_updates


# ---- the registry ----------------------------------------------------------------------------


@dataclass(frozen=True)
class AlgorithmEntry:
    name: str
    description: str
    config_cls: type
    build: Callable[..., Any]
    """`build(config, env, env_params, horizon) -> algorithm`, an `algorithm.Algorithm`;
    a hybrid's is a `hybrids.Composition` of the hybrid and its learner."""
    generational: bool = False
    """One iteration is one ES generation: curves.csv gets a `generation` column."""
    candidate_action_field: str | None = None
    """The boolean config field that makes the episodes which choose between candidates (ES
    candidates, E-A2C's selection episodes) act greedily; None: every episode samples."""
    host_envs: bool = True
    """Whether it trains on `gymnasium/ID` envs stepped on the host, whose running episodes
    are real envs: an algorithm that copies env states (eppo's members continue their
    parent's rollouts) cannot."""

    preset_path: Path | None = None
    """Its presets' file (`presets` gives the format); None: `presets/NAME.toml`,
    or, where there is none, the config's defaults as its one preset, `paper`."""

    @property
    def book(self) -> PresetBook:
        """Its presets (`preset_path`)."""
        return presets.load(self.name, self.preset_path)

    @property
    def presets(self) -> dict[str, dict[str, PresetEntry]]:
        """Preset name -> env key -> entry (`evoac.algorithms.presets`)."""
        return self.book.presets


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
    )
)
register(
    AlgorithmEntry(
        name="ppo",
        description="proximal policy optimisation, CleanRL's classic-control settings",
        config_cls=PPOConfig,
        build=PPO,
    )
)
register(
    AlgorithmEntry(
        name="es",
        candidate_action_field="greedy_actions",
        description="evolution strategy, reward-weighted combination of noises (paper 2.2)",
        config_cls=ESConfig,
        build=ES,
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="es-best",
        candidate_action_field="greedy_actions",
        description="evolution strategy, best candidate becomes the parent (paper 2.2)",
        config_cls=ESConfig,
        build=ES,
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="ars",
        candidate_action_field="greedy_actions",
        description="augmented random search as sb3-contrib runs it (Mania et al. 2018)",
        config_cls=ESConfig,
        build=ES,
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="vanilla-ea2c",
        candidate_action_field="greedy_actions",
        description="vanilla E-A2C: one ES update, then one A2C update, each iteration (paper 3.1)",
        config_cls=VanillaEA2CConfig,
        build=Composition(VanillaHybrid, A2C),
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="ea2c",
        candidate_action_field="selection_greedy",
        description="evolutionary A2C: a population of A2C learners, best one spawns (paper 3.2)",
        config_cls=EA2CConfig,
        build=Composition(EvolutionaryHybrid, A2C),
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="vanilla-eppo",
        candidate_action_field="greedy_actions",
        description="vanilla E-PPO: one ES update, then one PPO rollout and update, each iteration",
        config_cls=VanillaEPPOConfig,
        build=Composition(VanillaHybrid, PPO),
        generational=True,
    )
)
register(
    AlgorithmEntry(
        name="eppo",
        candidate_action_field="selection_greedy",
        host_envs=False,
        description="evolutionary PPO: a population of PPO learners, best one spawns",
        config_cls=EPPOConfig,
        build=Composition(EvolutionaryHybrid, PPO),
        generational=True,
    )
)


VARIANTS = ("greedy", "sampled")
"""How the episodes that choose between candidates act: argmax, or sampled like A2C's."""


def _candidate_field(algo: str, config: Any) -> str | None:
    field_name = get_entry(algo).candidate_action_field
    # E-A2C's selection episodes exist only when members are selected by extra episodes.
    if field_name == "selection_greedy" and config.selection_metric != "extra":
        return None
    return field_name


def candidate_actions(algo: str, config: Any) -> str:
    """The variant `config` of `algo` runs: 'greedy' or 'sampled' (see `VARIANTS`).

    Algorithms with no choosing episodes (A2C; E-A2C selecting by its members' own training
    episodes) sample everywhere: 'sampled'."""
    field_name = _candidate_field(algo, config)
    return "greedy" if field_name and getattr(config, field_name) else "sampled"


def variants(algo: str, config: Any) -> tuple[str, ...]:
    """The variants `config` of `algo` can run: both where a setting picks them, else its own."""
    return VARIANTS if _candidate_field(algo, config) else (candidate_actions(algo, config),)


def variant_overrides(algo: str, config: Any, variant: str) -> dict[str, Any]:
    """The field override that makes `config` run `variant` (empty if it already does)."""
    if variant not in variants(algo, config):
        raise EvoacError(
            f"variant {variant!r} is not available for {algo} with these settings; "
            f"available: {', '.join(variants(algo, config))}"
        )
    field_name = _candidate_field(algo, config)
    return {field_name: variant == "greedy"} if field_name else {}


def get_entry(algo: str) -> AlgorithmEntry:
    if algo not in ALGORITHMS:
        raise EvoacError(f"unknown algorithm {algo!r}; valid algorithms: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[algo]


DEFAULT_PRESET = "default"
"""The preset a run that names none gets (`resolve_preset`)."""


def resolve_preset(algo: str, preset: str, env_id: str | None = None) -> str:
    """The preset a run of `algo` on `env_id` asking for `preset` gets.

    `default` (a run naming no preset) is the env's entry of the algorithm's `[defaults]`
    (the paper's preset on the paper's envs, the zoo's elsewhere: benchmarks/zoo.md); `paper`
    for an algorithm the paper has no setting of (ppo) is its env's default too; any other
    name is itself. A `gymnasium/ID` env gets the presets of `ID`."""
    book = get_entry(algo).book
    if preset == DEFAULT_PRESET or (preset == "paper" and "paper" not in book.presets):
        return book.default_preset(env_id)
    return preset


def preset_entry(algo: str, preset: str, env_id: str | None = None) -> PresetEntry:
    """The entry of `preset` (`resolve_preset`d) that serves `env_id`; one-line errors for an
    unknown preset or one with no settings for the env."""
    entry = get_entry(algo)
    preset = resolve_preset(algo, preset, env_id)
    if preset not in entry.presets:
        raise EvoacError(
            f"unknown preset {preset!r} for {algo}; valid presets: {DEFAULT_PRESET} (the env's), "
            f"{', '.join(entry.presets)}"
        )
    return entry.book.entry(preset, env_id)


def default_budget(algo: str, preset: str = DEFAULT_PRESET, env_id: str | None = None) -> tuple:
    """`(max_episodes, max_steps)`: the default budget of `preset` on `env_id` (one is 0)."""
    entry = preset_entry(algo, preset, env_id)
    return entry.max_episodes, entry.max_steps


def build_config(
    algo: str,
    preset: str = DEFAULT_PRESET,
    overrides: dict[str, Any] | None = None,
    env_id: str | None = None,
) -> Any:
    """The config of `algo` under `preset` (`resolve_preset` on `env_id`, the entry for that
    env; None: the preset's `*` entry), with `overrides` (strings are parsed) applied."""
    values = preset_entry(algo, preset, env_id).values
    config = apply_overrides(get_entry(algo).config_cls(), values)
    return validate(apply_overrides(config, overrides or {}))
