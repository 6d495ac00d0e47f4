"""Config fields declared once with `option(...)`: their docs, checks, parsing and round trip."""

import dataclasses

import pytest

from evoac.algorithms.a2c import A2CConfig
from evoac.config import (
    apply_overrides,
    check_field,
    field_help,
    from_dict,
    option,
    parse_set_args,
    to_dict,
    validate,
)
from evoac.errors import EvoacError


@dataclasses.dataclass(frozen=True)
class Toy:
    lr: float = option(0.1, "step size", low=0.0, low_open=True)
    steps: int = option(3, "steps per update", low=1, high=10)
    kind: str = option("a", "which one", choices=("a", "b"))
    hidden: tuple[int, ...] = option((8,), "layer sizes", low=1)
    limit: float | None = option(None, "optional cap")
    flag: bool = option(False, "a switch")


def test_option_records_help_bounds_and_choices():
    steps, kind = dataclasses.fields(Toy)[1:3]
    assert steps.metadata["help"] == "steps per update"
    assert (steps.metadata["low"], steps.metadata["high"]) == (1, 10)
    assert kind.metadata["choices"] == ("a", "b")


def test_option_rejects_unhashable_defaults():
    with pytest.raises(TypeError, match="tuples"):
        option([1, 2], "a list")


def test_field_help_gives_name_help_default_and_choices():
    assert field_help(Toy)[:3] == [
        ("lr", "step size", 0.1, None),
        ("steps", "steps per update", 3, None),
        ("kind", "which one", "a", ("a", "b")),
    ]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"lr": 0.0}, "lr=0.0 is out of range; expected > 0.0"),
        ({"steps": 11}, "steps=11 is out of range; expected >= 1 and <= 10"),
        ({"kind": "c"}, "kind='c' is not allowed; expected one of a, b"),
        ({"hidden": (8, 0)}, "hidden=(8, 0) holds 0, which is out of range; expected each >= 1"),
        ({"lr": float("nan")}, "lr=nan is out of range; expected > 0.0"),
        ({"steps": 2.5}, "steps=2.5 is not a valid int"),
        ({"flag": 1}, "flag=1 is not a valid bool"),
    ],
)
def test_validate_names_the_field_and_what_is_allowed(changes, message):
    with pytest.raises(EvoacError) as err:
        validate(dataclasses.replace(Toy(), **changes))
    assert str(err.value) == message


def test_validate_accepts_the_defaults_and_ints_for_floats():
    assert validate(Toy(lr=1, limit=2)) == Toy(lr=1, limit=2)


def test_check_field_checks_one_value():
    check_field(Toy, "steps", 10)
    with pytest.raises(EvoacError, match="steps=0 is out of range"):
        check_field(Toy, "steps", 0)
    with pytest.raises(EvoacError, match="expected one of a, b"):
        check_field(Toy, "kind", "z")


def test_apply_overrides_parses_text_to_the_field_type():
    config = apply_overrides(
        Toy(),
        {"lr": "1e-3", "steps": "4", "hidden": "16,16", "limit": "none", "flag": "yes"},
    )
    assert config == Toy(lr=1e-3, steps=4, hidden=(16, 16), limit=None, flag=True)
    assert apply_overrides(Toy(), {"hidden": "[4, 5]"}).hidden == (4, 5)
    assert apply_overrides(Toy(), {"hidden": [4]}).hidden == (4,)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"lrr": "1"},
            "lrr='1' is not a field of Toy; valid fields: flag, hidden, kind, limit, lr,",
        ),
        ({"steps": "many"}, "steps='many' is not a valid int"),
        ({"flag": "maybe"}, "flag='maybe' is not a valid bool"),
        ({"kind": "c"}, "kind='c' is not allowed"),
    ],
)
def test_apply_overrides_rejects_bad_fields_and_values(overrides, message):
    with pytest.raises(EvoacError) as err:
        apply_overrides(Toy(), overrides)
    assert str(err.value).startswith(message)


def test_parse_set_args_splits_at_the_first_equals_sign():
    assert parse_set_args(["gamma=0.9", " a = b=c "]) == {"gamma": "0.9", "a": "b=c"}
    with pytest.raises(EvoacError, match="not of the form field=value"):
        parse_set_args(["gamma"])


def test_to_dict_and_from_dict_round_trip():
    config = A2CConfig(actor_hidden=(16, 16), activation="tanh")
    data = to_dict(config)
    assert data["actor_hidden"] == [16, 16]
    assert from_dict(A2CConfig, data) == config


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ([1], "Toy must be a mapping, got list"),
        ({"lrr": 1}, "unknown field 'lrr' for Toy"),
        ({"steps": 0}, "steps=0 is out of range"),
    ],
)
def test_from_dict_rejects_bad_records_in_one_line(data, message):
    with pytest.raises(EvoacError, match=message):
        from_dict(Toy, data)
