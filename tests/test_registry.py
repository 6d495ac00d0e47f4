"""Names -> algorithms: presets, variants of candidate actions, one-line errors."""

import pytest

from evoac.config import validate
from evoac.envs import EvoacError
from evoac.registry import (
    ALGORITHMS,
    build_config,
    candidate_actions,
    get_entry,
    variant_overrides,
    variants,
)


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_preset_builds_a_valid_config(name):
    entry = get_entry(name)
    # An algorithm without the paper's setting names a preset of its own for every env.
    assert "paper" in entry.presets or set(entry.env_presets.values()) <= set(entry.presets)
    assert "paper" in entry.presets or "*" in entry.env_presets
    for preset in entry.presets:
        config = build_config(name, preset)
        assert isinstance(config, entry.config_cls) and validate(config) is config


def test_unknown_names_give_one_line_errors_that_list_the_valid_ones():
    with pytest.raises(EvoacError, match="unknown algorithm 'nope'; valid algorithms: a2c"):
        get_entry("nope")
    with pytest.raises(EvoacError, match="unknown preset 'nope' for es; valid presets: paper"):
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
