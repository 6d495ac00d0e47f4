"""Names -> algorithms: presets, variants of candidate actions, one-line errors."""

import pytest

from evoac.algorithms.registry import (
    ALGORITHMS,
    build_config,
    candidate_actions,
    get_entry,
    variant_overrides,
    variants,
)
from evoac.config import validate
from evoac.errors import EvoacError


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_preset_builds_a_valid_config(name):
    entry = get_entry(name)
    # Every env's default is a preset the algorithm has; every entry names its source.
    assert set(entry.book.defaults.values()) <= set(entry.presets) and "*" in entry.book.defaults
    for preset, by_env in entry.presets.items():
        for env_key, preset_entry in by_env.items():
            env_id = None if env_key == "*" else env_key.rstrip("*") + ("x" * env_key.endswith("*"))
            config = build_config(name, preset, env_id=env_id)
            assert isinstance(config, entry.config_cls) and validate(config) is config
            assert preset_entry.source and (preset_entry.max_episodes or preset_entry.max_steps)


def test_unknown_names_give_one_line_errors_that_list_the_valid_ones():
    with pytest.raises(EvoacError, match="unknown algorithm 'nope'; valid algorithms: a2c"):
        get_entry("nope")
    valid = r"valid presets: default \(the env's\), paper"
    with pytest.raises(EvoacError, match=f"unknown preset 'nope' for es; {valid}"):
        build_config("es", "nope")


def test_variants_follow_the_setting_that_makes_candidates_act_greedily():
    es = build_config("es", "paper")
    assert candidate_actions("es", es) == "greedy" and variants("es", es) == ("greedy", "sampled")
    sampled = build_config("es", "paper", variant_overrides("es", es, "sampled"))
    assert sampled.greedy_actions is False and candidate_actions("es", sampled) == "sampled"
    # A2C samples everywhere; E-A2C's paper preset selects by its members' own episodes.
    for algo in ("a2c", "ea2c"):
        config = build_config(algo, "paper")
        assert variants(algo, config) == ("sampled",)
        assert variant_overrides(algo, config, "sampled") == {}
        with pytest.raises(EvoacError, match="variant 'greedy' is not available"):
            variant_overrides(algo, config, "greedy")
    # With selection episodes, E-A2C's selection_greedy picks the variant.
    extra = build_config("ea2c", "mountaincar")
    assert variants("ea2c", extra) == ("greedy", "sampled")
    assert variant_overrides("ea2c", extra, "sampled") == {"selection_greedy": False}


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_a_run_naming_no_preset_gets_the_papers_on_its_envs_and_the_zoos_elsewhere(name):
    from evoac.algorithms.registry import DEFAULT_PRESET, resolve_preset

    entry = get_entry(name)
    defaults = entry.book.defaults
    for env_id in ("CartPole-v0", "MountainCar-v0"):
        expected = "paper" if "paper" in entry.presets else resolve_preset(name, "paper", env_id)
        assert resolve_preset(name, DEFAULT_PRESET, env_id) == expected
    for env_id in ("CartPole-v1", "Acrobot-v1", "Pendulum-v1", "MountainCarContinuous-v0"):
        preset = resolve_preset(name, DEFAULT_PRESET, env_id)
        assert preset == defaults.get(env_id, defaults["*"]) and preset in entry.presets
        assert resolve_preset(name, DEFAULT_PRESET, f"gymnasium/{env_id}") == preset
    # Named presets are kept; an env the zoo does not know gets the paper's (or the "*" one).
    assert resolve_preset(name, "tuned", "Acrobot-v1") == "tuned"
    fallback = "paper" if "paper" in entry.presets else defaults["*"]
    assert resolve_preset(name, DEFAULT_PRESET, "my_envs:make") == fallback


def test_the_default_budget_and_preset_follow_the_env_and_named_ones_win():
    from evoac.api import configure

    run, config = configure("a2c", {"env_id": "Pendulum-v1"})
    assert (run.preset, run.max_episodes) == ("pendulum", 5000)  # the zoo's budget there
    assert config == build_config("a2c", "pendulum")
    run, _ = configure("a2c", {"env_id": "Pendulum-v1", "preset": "paper", "max_episodes": 300})
    assert (run.preset, run.max_episodes) == ("paper", 300)
    run, _ = configure("a2c", {"env_id": "CartPole-v0"})
    assert (run.preset, run.max_episodes) == ("paper", 1000)


def test_a_preset_resolves_to_its_envs_entry_and_refuses_envs_it_does_not_cover():
    from evoac.algorithms.registry import default_budget, preset_entry

    assert build_config("ppo", "rlzoo", env_id="CartPole-v0").num_steps == 32  # CartPole-v1's
    assert build_config("ppo", "rlzoo", env_id="gymnasium/Acrobot-v1").num_steps == 256
    assert default_budget("ppo", "rlzoo", "MountainCar-v0") == (0, 1_000_000)
    assert "hyperparams/ppo.yml @ 22e3ff2" in preset_entry("ppo", "rlzoo", "Pendulum-v1").source
    with pytest.raises(EvoacError, match="--preset rlzoo of a2c has no settings for env 'brax/"):
        build_config("a2c", "rlzoo", env_id="brax/hopper")
    # An entry that extends another preset takes its values for the same env, then its own.
    pendulum = build_config("eppo", "pendulum")
    assert (pendulum.num_steps, pendulum.population_size) == (512, 4)


def test_an_algorithm_registered_without_a_preset_file_has_its_defaults_as_paper(tmp_path):
    from evoac.algorithms.presets import load

    book = load("my-own-algo", tmp_path / "none.toml")
    entry = book.entry("paper", "CartPole-v1")
    assert entry.values == {} and entry.max_episodes == 1000 and book.default_preset("x") == "paper"
