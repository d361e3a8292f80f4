"""compare and sweep share one RunSettings: checked at construction, given as settings= or
as keywords, never both; a misspelt keyword names the setting meant."""

from __future__ import annotations

import pytest

from vform_eval.compare import compare
from vform_eval.run_settings import RunSettings
from vform_eval.sweep import sweep


def test_settings_and_keywords_give_the_same_comparison():
    by_keywords = compare("smoke", ["pf"], max_steps=4, overrides={"noise": False})
    settings = RunSettings(max_steps=4, overrides={"noise": False})
    by_settings = compare("smoke", ["pf"], settings=settings)
    strip = lambda r: [{k: v for k, v in row.items() if "time" not in k} for row in r["rows"]]  # noqa: E731
    assert strip(by_keywords) == strip(by_settings)
    with pytest.raises(TypeError):
        settings.overrides["noise"] = True  # frozen: a settings object is shared safely


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"max_step": 4}, r"unknown run setting 'max_step' \(did you mean 'max_steps'\?\)"),
        ({"max_steps": 0}, "max_steps must be None or >= 1, got 0"),
        ({"backend": "dask"}, "unknown backend 'dask'; choose from inproc, ray"),
        ({"address": "auto"}, "address names a Ray cluster: it needs backend='ray'"),
        ({"plots": "no"}, "plots must be True or False"),
    ],
)
def test_a_bad_setting_fails_before_any_episode(tmp_path, options, message):
    with pytest.raises(ValueError, match=message):
        compare("smoke", ["pf"], out=tmp_path / "cmp", **options)
    with pytest.raises(ValueError, match=message):
        sweep(tmp_path / "sweep", {"sigma_pos": [0.0]}, policies=["pf"], **options)
    assert not list(tmp_path.iterdir())


def test_settings_and_keywords_together_are_refused():
    with pytest.raises(ValueError, match="not both"):
        compare("smoke", ["pf"], settings=RunSettings(), max_steps=3)
