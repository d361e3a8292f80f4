"""Every results page is exactly what its saved records give (`make results` writes them):
a page edited by hand, or records changed without their page, fail here."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _study(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "studies" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("study", ["learning_results", "reference_results", "suite_results"])
def test_a_results_page_is_what_its_records_give(study):
    module = _study(study)
    assert module.PAGE.read_text() == module.page_text(), (
        f"{module.PAGE.relative_to(ROOT)} differs from its records: run `make results`"
    )
