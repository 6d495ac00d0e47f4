"""Algorithm names -> config class, constructor, presets and default budget.

A hybrid is a registration: a config class joining its settings and its learner's, and a
`hybrids.Composition` of the hybrid (Vanilla or Evolutionary) and the learner class.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from evoac.a2c import A2C, A2CConfig
from evoac.config import apply_overrides, validate
from evoac.envs import EvoacError
from evoac.es import ES, ESConfig
from evoac.hybrids import (
    Composition,
    EA2CConfig,
    EPPOConfig,
    EvolutionaryHybrid,
    VanillaEA2CConfig,
    VanillaEPPOConfig,
    VanillaHybrid,
)
from evoac.ppo import PPO, PPOConfig


@dataclass(frozen=True)
class AlgorithmEntry:
    name: str
    description: str
    config_cls: type
    build: Callable[..., Any]
    """`build(config, env, env_params, horizon) -> algorithm`, an `evoac.algorithm.Algorithm`;
    a hybrid's is a `hybrids.Composition` of the hybrid and its learner."""
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Named field overrides; `paper` holds the paper's settings."""
    default_max_episodes: int = 1000
    default_max_steps: int = 0
    """A default budget in env steps instead (0: none): for algorithms whose iterations run
    fixed-length rollouts, where episodes per iteration vary; then no default episode budget."""
    preset_descriptions: dict[str, str] = field(default_factory=dict)
    generational: bool = False
    """One iteration is one ES generation: curves.csv gets a `generation` column."""
    candidate_action_field: str | None = None
    """The boolean config field that makes the episodes which choose between candidates (ES
    candidates, E-A2C's selection episodes) act greedily; None: every episode samples."""
    host_envs: bool = True
    """Whether it trains on `gymnasium/ID` envs stepped on the host, whose running episodes
    are real envs: an algorithm that copies env states (eppo's members continue their
    parent's rollouts) cannot."""
    env_budgets: dict[str, int] = field(default_factory=dict)
    """A default episode budget on an env other than `default_max_episodes` (the zoo's, for
    an env whose tuned preset needs more episodes); ids as `env_presets`' keys, exact."""
    env_presets: dict[str, str] = field(default_factory=dict)
    """The preset a run naming none gets on each env id other than the paper's (a key ending
    in `*`: the ids it prefixes, the longest such key winning; `"*"`: every other env);
    `resolve_preset`. For an algorithm with no `paper` preset, also what `paper` stands for."""


ALGORITHMS: dict[str, AlgorithmEntry] = {}

# Exploration for sparse rewards (evoac.exploration), tuned on MountainCar-v0 but nothing in it
# knows that task: a small tanh actor on running-normalised observations, and novelty of the
# final observation mixed into the fitness (README, "MountainCar").
_EXPLORE_ES = {
    "actor_hidden": (16,),
    "activation": "tanh",
    "obs_norm": True,
    "novelty_weight": 0.2,
    "population_size": 20,
    "noise_std": 0.1,
    "learning_rate": 0.05,
    "antithetic": True,
}
_EXPLORE_ES_TEXT = (
    "obs_norm, novelty 0.2 (final obs), tanh 16 actor, population 20 antithetic, std 0.1, lr 0.05"
)


# Continuous control, tried by hand on Pendulum-v1 (2 seeds: greedy evaluations about -200 after
# 5000 episodes, where the paper's settings stay below -1300).
_PENDULUM_A2C = {
    "episodes_per_update": 8,
    "normalize_advantages": True,
    "gamma": 0.95,
    "actor_lr": 0.003,
    "critic_lr": 0.003,
    "actor_hidden": (64,),
    "critic_hidden": (64,),
}
_PENDULUM_A2C_TEXT = (
    "Pendulum-v1: 8 episodes/update, normalised advantages, gamma 0.95, Adam 0.003, "
    "64-unit actor and critic"
)


# Tuned on seeds 1000-1015 at 200k steps (scripts/sweeps/ppo-pendulum.md): CleanRL's settings
# end near -1100 there.
_PENDULUM_PPO = {
    "num_steps": 512,
    "learning_rate": 0.002,
    "anneal_lr": False,
    "gamma": 0.95,
    "update_epochs": 5,
    "clip_vloss": False,
    "ent_coef": 0.0,
    "norm_reward": True,
    "actor_hidden": (32, 32),
    "critic_hidden": (32, 32),
}
_PENDULUM_PPO_TEXT = (
    "Pendulum-v1: 4 envs x 512 steps, 5 epochs x 4 minibatches, Adam 0.002, gamma 0.95, "
    "rewards scaled by the return's std, no entropy bonus or value clipping, 32x32 tanh"
)

# CleanRL's ppo_continuous_action.py (MuJoCo: 2048-step rollouts, 32 minibatches, 10 epochs,
# Adam 3e-4 annealed, no entropy bonus, observations and rewards normalised), its rollout
# spread over 16 envs of 128 steps, which JAX steps side by side; annealed over 1M steps.
_BRAX_PPO = {
    "num_envs": 16,
    "num_steps": 128,
    "learning_rate": 3e-4,
    "anneal_iterations": 1_000_000 // (16 * 128),
    "num_minibatches": 32,
    "update_epochs": 10,
    "ent_coef": 0.0,
    "obs_norm": True,
    "norm_reward": True,
}
_BRAX_PPO_TEXT = (
    "Brax envs: 16 envs x 128 steps, 10 epochs x 32 minibatches, Adam 3e-4 annealed over 1M "
    "steps, observations and rewards normalised, no entropy bonus (CleanRL ppo_continuous_action)"
)


# The zoo's choices off the paper's envs (benchmarks/zoo.md, scripts/sweeps/zoo-tune.toml, seeds
# 1000 and up): an env's own preset where one won, the CartPole-tuned one on dense rewards,
# the exploration one (`mountaincar`) where the preset that wins needs it.
_A2C_HYBRID_ENV_PRESETS = {
    "CartPole-v1": "tuned",
    "Acrobot-v1": "tuned",
    "Pendulum-v1": "tuned",
    "MountainCarContinuous-v0": "mountaincar",
}


def register(entry: AlgorithmEntry) -> AlgorithmEntry:
    ALGORITHMS[entry.name] = entry
    return entry


register(
    AlgorithmEntry(
        name="a2c",
        description="episodic advantage actor-critic with Monte-Carlo returns (paper 2.1)",
        config_cls=A2CConfig,
        build=A2C,
        presets={
            "paper": {},
            "tuned": {"critic_lr": 0.03},
            "pendulum": _PENDULUM_A2C,
            "acrobot": {"actor_lr": 0.003, "normalize_advantages": True},
        },
        preset_descriptions={
            "paper": "critic 10 ReLU units, gamma 0.99, Adam 0.01, 1 episode/update",
            "tuned": "critic Adam 0.03 (scripts/sweeps/a2c.md)",
            "pendulum": _PENDULUM_A2C_TEXT,
            "acrobot": "Acrobot-v1: actor Adam 0.003, normalised advantages (zoo-tune.toml)",
        },
        env_presets={
            "CartPole-v1": "tuned",
            "Acrobot-v1": "acrobot",
            "Pendulum-v1": "pendulum",
            "MountainCarContinuous-v0": "paper",
        },
        env_budgets={"Pendulum-v1": 5000},
        default_max_episodes=1000,
    )
)
register(
    AlgorithmEntry(
        name="ppo",
        description="proximal policy optimisation, CleanRL's classic-control settings",
        config_cls=PPOConfig,
        build=PPO,
        presets={"cleanrl": {}, "pendulum": _PENDULUM_PPO, "brax": _BRAX_PPO},
        preset_descriptions={
            "cleanrl": "4 envs x 128 steps, 4 epochs x 4 minibatches, Adam 2.5e-4 annealed, "
            "clip 0.2, GAE 0.95, 64x64 tanh (CleanRL ppo.py)",
            "pendulum": f"{_PENDULUM_PPO_TEXT}; the default there and on MountainCarContinuous-v0",
            "brax": f"{_BRAX_PPO_TEXT}; the default there",
        },
        # The paper has no PPO: a run that names no preset gets its env's.
        env_presets={
            "Pendulum-v1": "pendulum",
            "MountainCarContinuous-v0": "pendulum",
            "brax/*": "brax",
            "*": "cleanrl",
        },
        # About 1000 iterations (512k steps, CleanRL's 500k) on CartPole-v1, where an
        # iteration counts as max(1, 512 // horizon) = 1 episode in the runner's budget.
        default_max_episodes=1000,
    )
)
register(
    AlgorithmEntry(
        name="es",
        candidate_action_field="greedy_actions",
        description="evolution strategy, reward-weighted combination of noises (paper 2.2)",
        config_cls=ESConfig,
        build=ES,
        presets={
            "paper": {"selection": "weighted"},
            "tuned": {"selection": "weighted", "learning_rate": 0.03},
            "mountaincar": {"selection": "weighted", **_EXPLORE_ES},
        },
        preset_descriptions={
            "paper": "population 50, std 0.1, lr 0.001, z-scored returns",
            "tuned": "lr 0.03 (scripts/sweeps/es.md)",
            "mountaincar": f"sparse rewards: {_EXPLORE_ES_TEXT}",
        },
        default_max_episodes=5000,
        env_presets={
            "CartPole-v1": "mountaincar",
            "Acrobot-v1": "mountaincar",
            "Pendulum-v1": "tuned",
            "MountainCarContinuous-v0": "mountaincar",
        },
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
        presets={
            "paper": {"selection": "best"},
            "tuned": {"selection": "best", "noise_std": 0.3, "population_size": 20},
        },
        preset_descriptions={
            "paper": "population 50, std 0.1, best candidate kept",
            "tuned": "population 20, std 0.3 (scripts/sweeps/es-best.md)",
        },
        default_max_episodes=5000,
        env_presets={
            "CartPole-v1": "tuned",
            "Acrobot-v1": "tuned",
            "Pendulum-v1": "tuned",
            "MountainCarContinuous-v0": "tuned",
        },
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
        presets={
            "paper": {"es_update": "weighted"},
            "tuned": {"es_update": "best", "actor_lr": 0.03},
            "mountaincar": {"es_update": "weighted", **_EXPLORE_ES, "actor_lr": 0.001},
        },
        preset_descriptions={
            "paper": "ES population 50, std 0.1, lr 0.001 (weighted), then A2C on 1 episode",
            "tuned": "best-candidate ES, A2C actor lr 0.03 (scripts/sweeps/vanilla-ea2c.md)",
            "mountaincar": f"sparse rewards: ES {_EXPLORE_ES_TEXT}; A2C actor lr 0.001",
        },
        default_max_episodes=10000,
        env_presets=_A2C_HYBRID_ENV_PRESETS,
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
        presets={
            "paper": {"population_size": 50, "noise_std": 0.1, "a2c_episodes": 5},
            "tuned": {"population_size": 10, "noise_std": 0.1, "a2c_episodes": 2},
            "mountaincar": {
                "actor_hidden": (16,),
                "activation": "tanh",
                "obs_norm": True,
                "novelty_weight": 0.1,
                "population_size": 20,
                "noise_std": 0.1,
                "a2c_episodes": 1,
                "actor_lr": 0.001,
                "selection_metric": "extra",
                "selection_episodes": 5,
                "selection_common": True,
            },
        },
        preset_descriptions={
            "paper": "50 learners x 5 A2C episodes, best by mean return, noise std 0.1 on actors",
            "tuned": "10 learners x 2 A2C episodes (scripts/sweeps/ea2c.md)",
            "mountaincar": "sparse rewards: obs_norm, novelty 0.1 (final obs), tanh 16 actor; "
            "20 learners x 1 A2C episode (actor lr 0.001), best by 5 greedy episodes on common "
            "start states",
        },
        default_max_episodes=5000,
        env_presets=_A2C_HYBRID_ENV_PRESETS,
        generational=True,
    )
)


# E-PPO: the learner's settings are ppo's on each env (CleanRL's, or Pendulum's tuned ones), the
# population a small one, as every member costs a PPO rollout of 512 steps per update.
_EPPO_POPULATION = {"population_size": 8, "noise_std": 0.05, "ppo_updates": 2}


def _eppo_population_text(learners: int) -> str:
    return f"{learners} PPO learners x 2 rollouts, best by mean return, noise std 0.05 on actors"


_EPPO_POPULATION_TEXT = _eppo_population_text(8)
# MountainCarContinuous-v0 (scripts/sweeps/eppo-mountaincar.md): the A2C hybrids' exploration
# (obs_norm, novelty of the final observation, greedy selection episodes on common start states)
# over PPO; parameter noise finds the flag, PPO's sampled actions alone seldom do.
_EPPO_MOUNTAINCAR = {
    "actor_hidden": (16,),
    "activation": "tanh",
    "obs_norm": True,
    "novelty_weight": 0.1,
    "population_size": 8,
    "noise_std": 0.1,
    "ppo_updates": 1,
    "selection_metric": "extra",
    "selection_episodes": 1,
    "selection_common": True,
}
_EPPO_MOUNTAINCAR_TEXT = (
    "sparse rewards: obs_norm, novelty 0.1 (final obs), tanh 16 actor; 8 PPO learners x 1 "
    "rollout, best by 1 greedy episode on common start states, noise std 0.1"
)
_VANILLA_EPPO_MOUNTAINCAR = {
    **{k: v for k, v in _EXPLORE_ES.items() if k != "learning_rate"},
    "es_learning_rate": _EXPLORE_ES["learning_rate"],
    "es_update": "weighted",
}
_EPPO_ENV_PRESETS = {
    "Pendulum-v1": "pendulum",
    "MountainCarContinuous-v0": "mountaincar",
    "brax/*": "brax",
    "*": "cleanrl",
}
_EPPO_BUDGET = 500_000
"""Env steps per seed, the default budget of both (CleanRL's 500k of PPO on CartPole-v1)."""

register(
    AlgorithmEntry(
        name="vanilla-eppo",
        candidate_action_field="greedy_actions",
        description="vanilla E-PPO: one ES update, then one PPO rollout and update, each iteration",
        config_cls=VanillaEPPOConfig,
        build=Composition(VanillaHybrid, PPO),
        presets={
            "cleanrl": {"population_size": 10},
            "pendulum": {**_PENDULUM_PPO, "population_size": 10},
            "mountaincar": _VANILLA_EPPO_MOUNTAINCAR,
            "brax": {**_BRAX_PPO, "population_size": 10},
        },
        preset_descriptions={
            "cleanrl": "ES population 10, std 0.1, lr 0.001 (weighted), then PPO's cleanrl "
            "rollout and epochs; the default but on Pendulum-v1, MountainCarContinuous-v0, brax/",
            "pendulum": f"ES population 10, then PPO {_PENDULUM_PPO_TEXT}; the default there",
            "brax": f"ES population 10, then PPO {_BRAX_PPO_TEXT}; the default there",
            "mountaincar": f"sparse rewards: ES {_EXPLORE_ES_TEXT}, then PPO (cleanrl); the "
            "default on MountainCarContinuous-v0",
        },
        env_presets=_EPPO_ENV_PRESETS,
        default_max_episodes=0,
        default_max_steps=_EPPO_BUDGET,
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
        presets={
            "cleanrl": _EPPO_POPULATION,
            # 4 learners: 8 solved 25% of the held-out seeds (scripts/sweeps/zoo-tune.toml)
            "pendulum": {**_PENDULUM_PPO, **_EPPO_POPULATION, "population_size": 4},
            "mountaincar": _EPPO_MOUNTAINCAR,
            "brax": {**_BRAX_PPO, **_EPPO_POPULATION},
        },
        preset_descriptions={
            "cleanrl": f"{_EPPO_POPULATION_TEXT}; PPO cleanrl; the default but on Pendulum-v1, "
            "MountainCarContinuous-v0, brax/",
            "pendulum": f"{_eppo_population_text(4)}; PPO {_PENDULUM_PPO_TEXT}; the default there",
            "mountaincar": f"{_EPPO_MOUNTAINCAR_TEXT}; the default on MountainCarContinuous-v0",
            "brax": f"{_EPPO_POPULATION_TEXT}; PPO {_BRAX_PPO_TEXT}; the default there",
        },
        env_presets=_EPPO_ENV_PRESETS,
        default_max_episodes=0,
        default_max_steps=_EPPO_BUDGET,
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
PAPER_ENVS = ("CartPole-v0", "MountainCar-v0")
"""The paper's environments, where an algorithm's `paper` preset is its default."""


def resolve_preset(algo: str, preset: str, env_id: str | None = None) -> str:
    """The preset a run of `algo` on `env_id` asking for `preset` gets.

    `default` (a run naming no preset) is `paper` on the paper's envs (`PAPER_ENVS`) and the
    env's tuned preset elsewhere (`AlgorithmEntry.env_presets`, benchmarks/zoo.md), `paper`
    where the algorithm has none for the env; `paper` for an algorithm the paper has no
    setting of (ppo) is its env's preset; any other name is itself. A `gymnasium/ID` env
    gets the presets of `ID`."""
    entry = get_entry(algo)
    has_paper = "paper" in entry.presets
    if preset not in (DEFAULT_PRESET, "paper") or (preset == "paper" and has_paper):
        return preset
    env_id = _task_id(env_id)
    if has_paper and env_id in PAPER_ENVS:
        return "paper"
    if env_id in entry.env_presets:
        return entry.env_presets[env_id]
    prefixes = [
        key for key in entry.env_presets if key.endswith("*") and env_id.startswith(key[:-1])
    ]
    if prefixes:
        return entry.env_presets[max(prefixes, key=len)]
    return "paper" if has_paper or not entry.presets else next(iter(entry.presets))


def default_max_episodes(algo: str, env_id: str | None = None) -> int:
    """`algo`'s default episode budget on `env_id` (0: none, a step budget instead)."""
    entry = get_entry(algo)
    return entry.env_budgets.get(_task_id(env_id), entry.default_max_episodes)


def _task_id(env_id: str | None) -> str:
    """The id the zoo's tables know `env_id` by: a `gymnasium/ID` env is the task `ID`."""
    return (env_id or "").removeprefix("gymnasium/")


def build_config(
    algo: str,
    preset: str = DEFAULT_PRESET,
    overrides: dict[str, Any] | None = None,
    env_id: str | None = None,
) -> Any:
    """The config of `algo` under `preset` (`resolve_preset` on `env_id`), with `overrides`
    (strings are parsed) applied."""
    entry = get_entry(algo)
    preset = resolve_preset(algo, preset, env_id)
    if preset not in entry.presets:
        raise EvoacError(
            f"unknown preset {preset!r} for {algo}; valid presets: {DEFAULT_PRESET} (the env's), "
            f"{', '.join(entry.presets)}"
        )
    config = apply_overrides(entry.config_cls(), entry.presets[preset])
    return validate(apply_overrides(config, overrides or {}))
