"""The ``hard`` suite (issue 12, item 5): the paper's future work as frozen entries whose own
env options are part of the task."""

from __future__ import annotations

import numpy as np
import pytest

from vform_env import suites
from vform_eval.compare import entry_env


def test_hard_suite_holds_every_condition_with_several_seeds():
    entries = suites.suite("hard")
    by_name: dict[str, list[int]] = {}
    for entry in entries:
        by_name.setdefault(entry.label.split("/")[0], []).append(entry.seed)
    assert set(by_name) == {
        "paper-crossing",
        "corridor-patrol",
        "forest-moving",
        "paper-comm",
        "paper-faults",
        "paper-failure",
        "field-21",
        "warehouse-people",
    }
    assert all(len(seeds) >= 3 for seeds in by_name.values())
    assert len({entry.label for entry in entries}) == len(entries)  # labels are unique


def test_each_entry_builds_the_env_its_condition_names():
    envs = {}
    for entry in suites.suite("hard"):
        if entry.seed == 0:
            envs[entry.label.split("/")[0]] = entry_env(entry, 5)
    for name in ("paper-crossing", "corridor-patrol", "forest-moving"):
        assert len(envs[name].moving) >= 3
        assert 0 < max(o.speed for o in envs[name].scenario.moving_obstacles) <= 0.5
    assert envs["paper-comm"].config.comm_loss == 0.3 and envs["paper-comm"].config.comm_delay == 2
    assert envs["paper-faults"].config.sigma_pos == 10 * 0.01
    assert envs["paper-failure"].config.failures == ("robot_1@60.0:stop",)
    assert envs["field-21"].formation.num_robots == 21
    # The 21-robot V starts on its map: the scenario was built for it.
    field = envs["field-21"]
    assert np.all(field.grid.contains(field.start_poses[:, :2]))


def test_a_comparison_may_add_env_options_but_not_change_an_entrys():
    entry = next(e for e in suites.suite("hard") if e.label == "paper-comm/0")
    assert suites.entry_options(entry, {"obs_ages": True})["comm_loss"] == 0.3
    assert suites.entry_options(entry, {"comm_loss": 0.3})["comm_loss"] == 0.3
    with pytest.raises(ValueError, match=r"fixes comm_loss=0\.3") as error:
        suites.entry_options(entry, {"comm_loss": 0.0})
    assert "paper-comm/0" in str(error.value)


def test_an_entry_with_a_bad_option_fails_when_loaded():
    with pytest.raises(ValueError, match="comm_loss"):
        suites.SuiteEntry("paper", 0, "0" * 64, None, (("comm_loss", 2.0),), "paper-comm")
    with pytest.raises(ValueError, match="unknown env option"):
        suites.SuiteEntry("paper", 0, "0" * 64, None, (("comm_lose", 0.1),), "x")
