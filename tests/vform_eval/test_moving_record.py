"""Moving obstacles and robot failures in a record, its run folder and its score.

A disc driven through a standing V gives counted contacts and a negative clearance that
the saved centres reproduce; failures are recorded with their step and mode, failed robots
are scored over their life and the goal on the survivors' re-formed V (checked against the
env's own termination); ``run.npz`` round-trips the new arrays, a run folder's metrics are
recomputed from it alone, and an older ``run.npz`` without them still loads.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import vform_env
from baselines.classic import PotentialFieldPolicy
from vform_env import render, scenarios
from vform_env.agents import Lineup
from vform_env.gridmap import GridMap
from vform_env.moving import MovingObstacle
from vform_eval import plots
from vform_eval.metrics import heading_error_deg, position_error
from vform_eval.record import OPTIONAL_ARRAYS, EpisodeRecord, RunFormatError
from vform_eval.rollout import record_episode
from vform_eval.run_folder import load_run, save_run, write_report
from vform_eval.video import run_frames
from vform_model.formation import FormationSpec
from vform_model.rules import formation_at_goal


class StandStill:
    """Sends every acting robot a zero command: the V stands where it starts."""

    def reset(self) -> None:
        pass

    def act(self, observations: dict, infos: dict) -> dict:
        return {agent: np.zeros(3, dtype=np.float32) for agent in infos}


def _crossing_scenario():
    # The open scenario's V stands around x = 8..11, y = 20..26 (the leader, robot_2, at
    # (11, 23)): a disc comes down x = 11 and runs into the leader.
    crossing = MovingObstacle(radius=0.8, speed=2.0, waypoints=[[11, 30], [11, 15]], mode="once")
    far = MovingObstacle(radius=0.5, speed=0.5, waypoints=[[60, 40], [80, 40]], mode="bounce")
    return scenarios.get_scenario("open", 0).with_moving((crossing, far))


@pytest.fixture(scope="module")
def crossing():
    env = vform_env.parallel_env(_crossing_scenario(), noise=False, max_steps=60)
    return record_episode(env, StandStill(), seed=0)


@pytest.fixture(scope="module")
def crossing_run(tmp_path_factory, crossing):
    out = tmp_path_factory.mktemp("moving") / "run"
    save_run(crossing, out, video=True)
    return out


@pytest.fixture(scope="module")
def failing():
    # The left wing tip stops, then the leader is removed: the others re-form twice.
    env = vform_env.parallel_env(
        "open", noise=False, failures=("robot_2@3.0:remove", "robot_0@1.0:stop")
    )
    return record_episode(env, PotentialFieldPolicy(env), seed=0)


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "run.npz") as data:
        return {key: data[key] for key in data.files}


def test_a_disc_driven_into_the_standing_v_collides_and_overlaps(crossing):
    m = crossing.metrics()
    assert crossing.moving_obstacles.shape == (len(crossing.t), 2, 2)
    assert crossing.moving_obstacle_radius.tolist() == [0.8, 0.5]
    assert m["moving_obstacles"] == 2
    assert m["collisions"] >= 1 and m["robots"]["robot_2"]["collisions"] >= 1
    assert m["min_moving_clearance"] < 0 and m["robots"]["robot_2"]["min_moving_clearance"] < 0
    # The open map has no cells: all of the clearance is the moving discs'.
    assert m["min_clearance"] == m["min_moving_clearance"]
    # Recomputed from the saved centres alone, surface to surface.
    gap = crossing.poses[:, :, None, :2] - crossing.moving_obstacles[:, None]
    surface = np.hypot(gap[..., 0], gap[..., 1]) - crossing.moving_obstacle_radius
    expected = surface.min(axis=-1) - crossing.robot_radius
    assert m["min_moving_clearance"] == pytest.approx(expected.min())
    for i, name in enumerate(crossing.agents):
        assert m["robots"][name]["min_moving_clearance"] == pytest.approx(expected[:, i].min())
    # The centres are the obstacles' paths: the crossing one came down x = 11 at 2 units/s.
    centres = crossing.moving_obstacles[:, 0]
    assert np.allclose(centres[:, 0], 11.0)
    assert centres[0, 1] == pytest.approx(30.0) and centres[10, 1] == pytest.approx(28.0)
    assert m["failures"] == [] and (crossing.failed_at == -1).all()


def test_clearance_takes_the_nearer_of_cells_and_discs():
    occupancy = np.zeros((20, 20), dtype=bool)
    occupancy[0, :] = True  # a wall along y in [0, 1]
    poses = np.zeros((3, 2, 3))
    poses[:, 0, :2] = [5.0, 3.0]  # 2 - 0.3 from the wall
    poses[:, 1, :2] = [15.0, 10.0]
    centres = np.array([[[15.0, 11.5]], [[15.0, 11.0]], [[15.0, 18.0]]])  # near robot 1 once
    record = _record(GridMap(occupancy), poses, centres=centres, radius=np.array([0.5]))
    m = record.metrics()
    assert m["robots"]["robot_0"]["min_clearance"] == pytest.approx(2.0 - 0.3)
    assert m["robots"]["robot_1"]["min_moving_clearance"] == pytest.approx(1.0 - 0.5 - 0.3)
    assert m["robots"]["robot_1"]["min_clearance"] == pytest.approx(0.2)
    assert m["min_clearance"] == pytest.approx(0.2)
    assert m["min_moving_clearance"] == pytest.approx(0.2)
    assert _record(GridMap(occupancy), poses).metrics()["min_moving_clearance"] is None


def test_the_run_folder_keeps_the_arrays_and_report_recomputes_the_metrics(
    crossing_run, crossing, tmp_path
):
    loaded = load_run(crossing_run)
    assert np.array_equal(loaded.moving_obstacles, crossing.moving_obstacles)
    assert np.array_equal(loaded.moving_obstacle_radius, crossing.moving_obstacle_radius)
    assert np.array_equal(loaded.failed_at, crossing.failed_at)
    meta = json.loads((crossing_run / "meta.json").read_text())
    assert [o["radius"] for o in meta["moving_obstacles"]] == [0.8, 0.5]
    # What the episode ran under, every option the scenario left resolved (the V, the scale).
    assert meta["env_options"] == {
        "num_robots": 5,
        "spacing": 2.0,
        "half_angle_deg": 45.0,
        "leader_index": 2,
        "max_steps": 60,
        "noise": False,
        "reward": "learning",
        "observation": "v2",
        "length_scale": 1.0,
    }
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(crossing_run / "run.npz", copy / "run.npz")
    shutil.copy(crossing_run / "meta.json", copy / "meta.json")
    write_report(copy)
    assert json.loads((copy / "metrics.json").read_text()) == json.loads(
        (crossing_run / "metrics.json").read_text()
    )


def test_failures_are_recorded_and_failed_robots_scored_over_their_life(failing):
    assert failing.failed_at.tolist() == [10, -1, 30, -1, -1]
    assert failing.failure_mode.tolist() == ["stop", "", "remove", "", ""]
    m = failing.metrics()
    assert m["failures"] == [
        {"agent": "robot_0", "step": 10, "time_s": pytest.approx(1.0), "mode": "stop"},
        {"agent": "robot_2", "step": 30, "time_s": pytest.approx(3.0), "mode": "remove"},
    ]
    # Padded rows of failed robots: no rewards, contacts, commands or solve times.
    assert (failing.rewards[10:, 0] == 0).all() and (failing.rewards[30:, 2] == 0).all()
    assert (failing.commands[10:, 0] == 0).all() and np.isnan(failing.solve_time).all()
    assert (failing.rewards[:10, 0] != 0).any()
    pos = position_error(failing.poses, failing.targets)
    head = heading_error_deg(failing.poses, failing.targets)
    for i, stop in ((0, 10), (2, 30), (1, len(failing.t))):
        robot = m["robots"][failing.agents[i]]
        assert robot["pos_error"]["avg"] == pytest.approx(pos[:stop, i].mean())
        assert robot["heading_error_deg"]["max"] == pytest.approx(head[:stop, i].max())
    flying = failing.flying()
    assert m["mean_pos_error"] == pytest.approx(pos[flying].mean())
    # From a failure on, the env holds the robot's target on its pose.
    assert np.allclose(failing.targets[30:, 2], failing.poses[30:, 2])


def test_the_goal_is_scored_on_the_survivors_as_the_env_terminates(failing):
    spec = FormationSpec(num_robots=5)
    survivors = Lineup.of(spec, np.array([False, True, False, True, True]))
    assert failing.leaders()[[0, 15, 40, -1]].tolist() == [2, 2, survivors.leader, survivors.leader]
    m = failing.metrics()
    # The env ended the episode at the goal; the score says so at the same step.
    assert failing.terminated and m["goal_reached"]
    assert m["time_to_goal_s"] == pytest.approx(failing.t[-1])
    # The original rule (every robot, the removed leader leading) would never say so.
    assert not formation_at_goal(
        failing.poses[-1],
        failing.targets[-1],
        failing.t[-1],
        failing.leader,
        failing.goal,
        failing.reference_duration,
        failing.goal_tolerance,
        failing.slot_tolerance,
    )


def test_a_synthetic_goal_needs_the_reformed_leader_at_the_goal():
    poses = np.zeros((4, 5, 3))
    poses[:, :, 0] = np.arange(5) * 3.0  # everyone in its target (targets = poses)
    goal = poses[0, 1, :2].copy()  # robot_1 stands on the goal; the leader robot_2 does not
    failed_at = np.array([-1, -1, 2, -1, -1])
    record = _record(
        GridMap(np.zeros((5, 20), dtype=bool)),
        poses,
        failed_at=failed_at,
        mode=np.array(["", "", "stop", "", ""]),
        goal=goal,
    )
    assert record.leaders().tolist() == [2, 2, 1, 1]  # reform: robot_1 takes over
    assert record.metrics()["goal_reached"] and record.metrics()["time_to_goal_s"] == 0.2
    no_failure = _record(GridMap(np.zeros((5, 20), dtype=bool)), poses, goal=goal)
    assert not no_failure.metrics()["goal_reached"]


def test_the_failures_run_folder_round_trips_and_recomputes(failing, tmp_path):
    out = tmp_path / "run"
    metrics = save_run(failing, out, video=True)
    assert [f["agent"] for f in metrics["failures"]] == ["robot_0", "robot_2"]
    data = _arrays(out)
    assert data["failed_at"].tolist() == [10, -1, 30, -1, -1]
    assert data["failure_mode"].tolist() == ["stop", "", "remove", "", ""]
    assert data["moving_obstacles"].shape == (len(failing.t), 0, 2)
    failures = json.loads((out / "meta.json").read_text())["env_options"]["failures"]
    assert failures == "robot_2@3.0:remove,robot_0@1.0:stop"  # as --set failures=... takes it
    before = (out / "metrics.json").read_text()
    write_report(out)
    assert json.loads((out / "metrics.json").read_text()) == json.loads(before)


def test_an_older_run_without_the_new_arrays_still_loads(crossing_run, tmp_path):
    folder = tmp_path / "old"
    folder.mkdir()
    shutil.copy(crossing_run / "meta.json", folder / "meta.json")
    arrays = {k: v for k, v in _arrays(crossing_run).items() if k not in OPTIONAL_ARRAYS}
    np.savez_compressed(folder / "run.npz", **arrays)
    record = load_run(folder)
    assert record.moving_obstacles.shape == (len(record.t), 0, 2)
    assert record.moving_obstacle_radius.shape == (0,)
    assert (record.failed_at == -1).all() and record.formation_spec() is None
    metrics = write_report(folder)
    assert metrics["min_moving_clearance"] is None and metrics["failures"] == []
    assert metrics["collisions"] == load_run(crossing_run).metrics()["collisions"]


def _set(key, value):
    def change(arrays):
        arrays[key] = value(arrays[key]) if callable(value) else value
        return arrays

    return change


def _drop(key):
    def change(arrays):
        del arrays[key]
        return arrays

    return change


BAD = {
    "radius-zero": (_set("moving_obstacle_radius", np.array([0.8, 0.0])), "must be > 0"),
    "radius-nan": (_set("moving_obstacle_radius", np.array([0.8, np.nan])), "not finite"),
    "centres-shape": (_set("moving_obstacles", lambda a: a[:, :1]), "moving_obstacles has shape"),
    "centres-short": (_set("moving_obstacles", lambda a: a[:-1]), "moving_obstacles has shape"),
    "centres-nan": (
        _set(
            "moving_obstacles",
            lambda a: np.where(np.arange(a.shape[0])[:, None, None] == 3, np.nan, a),
        ),
        "moving_obstacles is not finite at index (3, 0, 0)",
    ),
    "centres-alone": (
        _drop("moving_obstacle_radius"),
        "moving_obstacles is given without 'moving_obstacle_radius'",
    ),
    "failed-range": (_set("failed_at", np.array([0, -1, -1, -1, -1])), "failed_at of robot_0 is 0"),
    "failed-late": (_set("failed_at", np.array([-1, 99, -1, -1, -1])), "failed_at of robot_1"),
    "failed-float": (_set("failed_at", np.full(5, -1.0)), "failed_at must hold integers"),
    "mode-missing": (
        _set("failed_at", np.array([-1, 5, -1, -1, -1])),
        "failure_mode of robot_1 is ''",
    ),
    "mode-unknown": (_set("failure_mode", np.array(["", "", "melt", "", ""])), "is 'melt'"),
    "mode-alone": (_drop("failed_at"), "failure_mode is given without 'failed_at'"),
    "too-many": (
        lambda a: _set("failure_mode", np.array(["stop"] * 4 + [""]))(
            _set("failed_at", np.array([3, 3, 3, 3, -1]))(a)
        ),
        "leaves no V",
    ),
}


@pytest.mark.parametrize(("damage", "fault"), BAD.values(), ids=BAD.keys())
def test_bad_new_arrays_are_refused_naming_the_fault(crossing_run, tmp_path, damage, fault):
    folder = tmp_path / "damaged"
    folder.mkdir()
    shutil.copy(crossing_run / "meta.json", folder / "meta.json")
    np.savez_compressed(folder / "run.npz", **damage(_arrays(crossing_run)))
    with pytest.raises(RunFormatError, match=re.escape(fault)) as caught:
        load_run(folder)
    assert str(caught.value).startswith(f"{folder / 'run.npz'}: ")


def test_failures_without_the_formation_spec_are_refused(failing):
    with pytest.raises(RunFormatError, match="re-formed V cannot be rebuilt"):
        dataclasses.replace(failing, formation_spacing=None, formation_half_angle_deg=None)
    with pytest.raises(RunFormatError, match="do not match"):
        dataclasses.replace(failing, branch=-failing.branch)


def test_video_frames_draw_the_moving_discs_and_grey_failed_robots(crossing, failing):
    moving_colour, failed_colour = render.PALETTE[6], render.PALETTE[7]
    frames = list(run_frames(crossing, every=20))
    assert all((frame == moving_colour).all(axis=-1).any() for frame in frames)
    frames = list(run_frames(failing, every=200))
    assert not (frames[0] == failed_colour).all(axis=-1).any()
    assert (frames[-1] == failed_colour).all(axis=-1).any()  # robot_0 stopped; robot_2 removed


def test_plots_stay_readable_for_many_robots(monkeypatch, tmp_path):
    figures = []

    class Spy(plots.Figure):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            figures.append(self)

    monkeypatch.setattr(plots, "Figure", Spy)
    env = vform_env.parallel_env(
        scenarios.get_scenario("open", 0, FormationSpec(num_robots=41)).with_moving(
            (MovingObstacle(0.8, 1.0, [[5, 5], [40, 5]]),)
        ),
        noise=False,
        max_steps=12,
        failures=("robot_3@0.5:stop",),
    )
    record = record_episode(env, StandStill(), seed=0)
    save_run(record, tmp_path / "many")
    labels = [[text.get_text() for text in fig.axes[0].get_legend().get_texts()] for fig in figures]
    assert all(len(entries) <= 12 for entries in labels), labels
    trajectories = labels[0]
    assert {"robot failed", "moving obstacle", "robot_20 (leader)"} <= set(trajectories)


def _record(
    grid: GridMap,
    poses: np.ndarray,
    centres: np.ndarray | None = None,
    radius: np.ndarray | None = None,
    failed_at: np.ndarray | None = None,
    mode: np.ndarray | None = None,
    goal: np.ndarray | None = None,
) -> EpisodeRecord:
    steps, n = len(poses) - 1, poses.shape[1]
    spec = FormationSpec(num_robots=n)
    formation = spec.build()
    return EpisodeRecord(
        t=np.arange(steps + 1) * 0.1,
        poses=poses,
        measured=poses,
        targets=poses,
        commands=np.zeros((steps, n, 3)),
        reference=poses[:, 0],
        collisions=np.zeros((steps, n), dtype=np.int64),
        rewards=np.zeros((steps, n)),
        act_time=np.full(steps, 1e-3),
        solve_time=np.full((steps, n), np.nan),
        cycle_time=np.full(steps, 1e-3),
        iterations=np.zeros((steps, n), dtype=np.int64),
        grid=grid,
        robot_radius=0.3,
        agents=[f"robot_{i}" for i in range(n)],
        leader=formation.leader,
        layer=formation.layer,
        branch=formation.branch,
        goal=np.array([99.0, 99.0]) if goal is None else goal,
        reference_duration=0.0,
        goal_tolerance=0.5,
        slot_tolerance=0.5,
        terminated=False,
        moving_obstacles=centres,
        moving_obstacle_radius=radius,
        failed_at=failed_at,
        failure_mode=mode,
        formation_spacing=spec.spacing,
        formation_half_angle_deg=spec.half_angle_deg,
    )
