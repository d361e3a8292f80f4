"""The reference results (the smoke suite's dmpc / pf / random, the paper run's metrics and
closed loop) hold for the code as it is (the page made from them is checked by
tests/test_results_pages.py): a change of behaviour fails here until its commit updates them
(``python studies/reference_results.py collect``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_SPEC = importlib.util.spec_from_file_location(
    "reference_results", ROOT / "studies" / "reference_results.py"
)
reference = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(reference)


def test_the_saved_reference_results_hold_for_the_code(capsys):
    differences = reference.check()
    assert not differences, (
        "behaviour changed: "
        + "; ".join(differences[:5])
        + " (if intended: python studies/reference_results.py collect, and commit the files)"
    )


def test_a_changed_number_is_reported(monkeypatch):
    saved = {"rows": [{"policy": "dmpc", "collisions": 0, "mean_pos_error": 0.1}]}
    fresh = {"rows": [{"policy": "dmpc", "collisions": 1, "mean_pos_error": 0.1 + 1e-12}]}
    assert reference._differences(saved, fresh, "smoke") == [
        "smoke.rows[0].collisions: 0 saved, 1 now"
    ]
