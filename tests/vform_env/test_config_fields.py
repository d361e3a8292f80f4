"""Each EnvConfig field declares its doc, unit, check and length scaling beside it: nothing
is kept in a hand-made list of names, and the docstring is generated from the fields."""

from __future__ import annotations

import dataclasses

import pytest

from vform_env.config import SCALED_LENGTHS, SCALED_SPEEDS, EnvConfig
from vform_model.validation import options_of

# Checked against other fields instead (safety_radius > obstacle_radius), or converted
# (failures: parsed to a tuple of checked strings) in __post_init__.
_CROSS_CHECKED = {"safety_radius", "failures"}


def test_every_field_is_declared_with_its_doc_and_check():
    declared = options_of(EnvConfig)
    assert [f.name for f in declared] == [f.name for f in dataclasses.fields(EnvConfig)]
    for f in declared:
        assert f.metadata["doc"].strip(), f.name
        assert f.metadata["check"] is not None or f.name in _CROSS_CHECKED, f.name
        assert f"        {f.name}: " in EnvConfig.__doc__, f.name  # the generated Attributes


def test_every_scaled_field_is_a_length_or_speed_in_map_units():
    assert SCALED_SPEEDS == ("v_max",)
    assert "robot_radius" in SCALED_LENGTHS and "dt" not in SCALED_LENGTHS
    for name in (*SCALED_LENGTHS, *SCALED_SPEEDS):
        assert "[map units" in EnvConfig.field_doc(name), name
    scaled = EnvConfig(length_scale=2.0)
    for name in (*SCALED_LENGTHS, *SCALED_SPEEDS):
        default = next(f.default for f in dataclasses.fields(EnvConfig) if f.name == name)
        assert getattr(scaled, name) == 2.0 * default, name
    assert scaled.w_max == EnvConfig().w_max and scaled.dt == EnvConfig().dt


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"dt": 0}, "dt must be finite and > 0, got 0"),
        ({"num_robots": 1}, "num_robots must be None or an int in [2, 5000], got 1"),
        ({"reward": "papr"}, "reward must be 'paper' or 'learning', got 'papr'"),
        ({"comm_burst": 0.5}, "comm_burst must be finite and >= 1 (1: independent losses)"),
        ({"measurement_dropout": 1.0}, "measurement_dropout must be a probability in [0, 1) (1"),
        ({"noise": "yes"}, "noise must be None, True or False, got 'yes'"),
        ({"length_scale": 0.0}, "length_scale must be None or a number in [1e-6, 1e6]"),
    ],
)
def test_a_bad_value_names_the_field_and_what_it_must_be(options, message):
    with pytest.raises(ValueError) as error:
        EnvConfig(**options)
    assert str(error.value).startswith(message)


def test_a_misspelt_key_gets_a_suggestion_not_a_list():
    with pytest.raises(
        ValueError, match=r"unknown env option 'comm_los' \(did you mean 'comm_loss'\?\)"
    ):
        EnvConfig.from_overrides({"comm_los": 0.1})
    with pytest.raises(ValueError, match=r"unknown env option\(s\) \['zzz'\]; valid: num_robots"):
        EnvConfig.from_overrides({"zzz": 1})


def test_the_env_docstring_is_its_doc_page_in_pettingzoos_form():
    import importlib
    import re

    doc = importlib.import_module("vform_env.env").__doc__
    titles = re.findall(r"\n([A-Z][^\n]*)\n-{3,}\n", doc)
    pettingzoo = ["Description", "Action space", "Observation space", "Rewards", "Starting state",
                  "Episode end", "Arguments"]  # fmt: skip
    assert titles[: len(pettingzoo)] == pettingzoo and titles[-1] == "Version history"
    versions = doc.split("Version history\n---------------\n")[1]
    bullets = re.findall(r"^\* (v\d+):", versions, re.M)
    assert bullets == ["v2", "v1", "v0"]
    assert len(versions.strip().splitlines()) <= 12  # a line or so per version; details in
    assert "docs/changelog.md" in versions  # the changelog
