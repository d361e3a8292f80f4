"""``vform run --moving FILE`` and runs with failures: what the folder records, that ``vform
report`` recomputes it, and that a bad file is one line (file, obstacle, field) before any
episode."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from vform_cli import run_cmd
from vform_cli.main import main
from vform_env.moving import MAX_FILE_BYTES

MOVING = """\
moving_obstacles:
  - {radius: 0.8, speed: 2.0, waypoints: [[11, 30], [11, 15]], mode: once}
  - {radius: 0.5, speed: 0.4, waypoints: [[40, 10], [60, 10], [60, 30]], mode: loop,
     start_delay: 1.0}
"""


@pytest.fixture(scope="module")
def moving_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli_moving")
    path = folder / "people.yaml"
    path.write_text(MOVING)
    out = folder / "run"
    code = main(
        [
            "run",
            "--scenario",
            "open",
            "--policy",
            "pf",
            "--max-steps",
            "40",
            "--moving",
            str(path),
            "--set",
            "failures=robot_0@1.0:stop,robot_4@2.5:remove",
            "--set",
            "comm_loss=0.2",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return out, path


def test_the_folder_says_what_ran(moving_run):
    out, path = moving_run
    with np.load(out / "run.npz") as data:
        assert data["moving_obstacles"].shape == (41, 2, 2)
        assert data["moving_obstacle_radius"].tolist() == [0.8, 0.5]
        assert data["failed_at"].tolist() == [10, -1, -1, -1, 25]
        assert data["failure_mode"].tolist() == ["stop", "", "", "", "remove"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["moving_file"] == str(path)
    assert [o["mode"] for o in meta["moving_obstacles"]] == ["once", "loop"]
    assert meta["moving_obstacles"][1]["start_delay"] == 1.0
    assert meta["env_overrides"] == {
        "failures": "robot_0@1.0:stop,robot_4@2.5:remove",
        "comm_loss": 0.2,
        "max_steps": 40,
    }
    assert meta["env_options"]["failures"] == "robot_0@1.0:stop,robot_4@2.5:remove"
    assert meta["env_options"]["comm_loss"] == 0.2
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["moving_obstacles"] == 2 and metrics["min_moving_clearance"] is not None
    assert [(f["agent"], f["step"], f["mode"]) for f in metrics["failures"]] == [
        ("robot_0", 10, "stop"),
        ("robot_4", 25, "remove"),
    ]


def test_report_recomputes_every_number_from_run_npz(moving_run, tmp_path, capsys):
    out, _ = moving_run
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(out / "run.npz", copy / "run.npz")
    shutil.copy(out / "meta.json", copy / "meta.json")
    assert main(["report", str(copy)]) == 0
    capsys.readouterr()
    assert json.loads((copy / "metrics.json").read_text()) == json.loads(
        (out / "metrics.json").read_text()
    )
    assert (copy / "table2.md").read_text() == (out / "table2.md").read_text()


def test_a_run_without_moving_or_failures_records_neither(tmp_path):
    out = tmp_path / "plain"
    args = ["run", "--scenario", "open", "--policy", "pf", "--max-steps", "3", "--quiet"]
    assert main([*args, "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert "moving_file" not in meta and "moving_obstacles" not in meta
    # Every option in force that is not EnvConfig's default: the current version's two among
    # them, and those the scenario left to resolve (the V, its noise, the scale).
    assert meta["env_options"] == {
        "num_robots": 5,
        "spacing": 2.0,
        "half_angle_deg": 45.0,
        "leader_index": 2,
        "max_steps": 3,
        "noise": True,
        "reward": "learning",
        "observation": "v2",
        "length_scale": 1.0,
    }
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["failures"] == [] and metrics["min_moving_clearance"] is None


BAD_FILES = {
    "missing-field": (
        "moving_obstacles:\n  - {radius: 1, speed: 1, waypoints: [[0, 0]]}\n"
        "  - {radius: 1, waypoints: [[0, 0]]}\n",
        ["obstacle 1", "'speed'"],
    ),
    "negative-radius": (
        "moving_obstacles:\n  - {radius: -1, speed: 1, waypoints: [[0, 0]]}\n",
        ["obstacle 0", "radius"],
    ),
    "bad-mode": (
        "- {radius: 1, speed: 1, waypoints: [[0, 0], [3, 3]], mode: zigzag}\n",
        ["obstacle 0", "mode"],
    ),
    "misspelt-field": (
        "moving_obstacles:\n  - {radius: 1, sped: 1, waypoints: [[0, 0]]}\n",
        ["obstacle 0", "sped"],
    ),
    "bad-waypoints": (
        "moving_obstacles:\n  - {radius: 1, speed: 1, waypoints: [1, 2, 3]}\n",
        ["obstacle 0", "waypoints"],
    ),
    "not-yaml": ("moving_obstacles: [{radius: 1\n", ["not valid"]),
    "not-a-list": ("moving_obstacles: 7\n", ["expected a list"]),
    "mixed-type-keys": (
        "moving_obstacles:\n  - {radius: 1, speed: 1, waypoints: [[0, 0]], 1: x, a: y}\n",
        ["obstacle 0", "unknown field(s) ['a', 1]"],
    ),
    "string-waypoints": (
        "- {radius: 1, speed: 1, waypoints: [['1', '2']]}\n",
        ["obstacle 0", "waypoints[0] must be [x, y] of numbers"],
    ),
    "bool-waypoints": (
        "- {radius: 1, speed: 1, waypoints: [[true, 2]]}\n",
        ["obstacle 0", "waypoints[0] must be [x, y] of numbers"],
    ),
    "huge-radius": (
        "- {radius: 1.0e+300, speed: 1, waypoints: [[0, 0]]}\n",
        ["obstacle 0", "radius must be <= 1e+06"],
    ),
    "nested-5000": ("moving_obstacles: " + "[" * 5000 + "]" * 5000 + "\n", ["MAX_DEPTH"]),
    "aliases": (
        "a: &o {radius: 1, speed: 1, waypoints: [[0, 0]]}\nmoving_obstacles: ["
        + ", ".join(["*o"] * 10_000)
        + "]\n",
        ["MAX_ALIASES"],
    ),
}


@pytest.mark.parametrize(("text", "expected"), BAD_FILES.values(), ids=BAD_FILES.keys())
def test_a_bad_moving_file_is_one_line_before_the_episode(
    tmp_path, capsys, monkeypatch, text, expected
):
    def no_episode(*_, **__):
        raise AssertionError("the episode started")

    monkeypatch.setattr(run_cmd, "record_episode", no_episode)
    path = tmp_path / "moving.yaml"
    path.write_text(text)
    out = tmp_path / "run"
    code = main(["run", "--scenario", "open", "--moving", str(path), "--quiet", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("vform run: error: "), err
    assert str(path) in err and all(part in err for part in expected), err
    assert not out.exists()


@pytest.mark.parametrize("kind", ["fifo", "device", "folder", "huge"])
def test_a_moving_file_that_is_not_a_small_regular_file_is_refused_unread(tmp_path, capsys, kind):
    path = tmp_path / "moving.yaml"
    if kind == "fifo":
        os.mkfifo(path)  # reading it would block until a writer comes
    elif kind == "device":
        path = Path("/dev/zero")  # reading it would never end
    elif kind == "folder":
        path.mkdir()
    else:
        with path.open("wb") as handle:
            handle.truncate(MAX_FILE_BYTES + 1)
    out = tmp_path / "run"
    code = main(["run", "--scenario", "open", "--moving", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and str(path) in err, err
    assert ("MAX_FILE_BYTES" if kind == "huge" else "not a regular file") in err, err
    assert not out.exists()


def test_a_missing_moving_file_is_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    missing = tmp_path / "nowhere.yaml"
    code = main(["run", "--scenario", "open", "--moving", str(missing), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and str(missing) in err, err
    assert not out.exists()


def test_a_dmpc_run_with_a_failure_keeps_table_3(tmp_path):
    out = tmp_path / "dmpc"
    args = ["run", "--scenario", "paper", "--policy", "dmpc", "--max-steps", "30", "--quiet"]
    assert main([*args, "--set", "failures=robot_2@1.0:remove", "--out", str(out)]) == 0
    with np.load(out / "run.npz") as data:
        solve, failed_at = data["solve_time"], data["failed_at"]
    # The removed leader solves nothing from its failure on; every other entry is real.
    assert failed_at.tolist() == [-1, -1, 10, -1, -1]
    assert np.isnan(solve[10:, 2]).all() and np.isfinite(np.delete(solve, 2, axis=1)).all()
    assert np.isfinite(solve[:10, 2]).all()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["solver"]["max_solve_s"] == np.nanmax(solve)
    assert "n/a" not in (out / "table3.md").read_text()
