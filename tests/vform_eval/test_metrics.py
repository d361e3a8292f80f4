import numpy as np
import pytest

from vform_env.gridmap import GridMap
from vform_eval.metrics import (
    goal_reached_step,
    heading_error_deg,
    position_error,
    solver_metrics,
)
from vform_eval.record import EpisodeRecord


def test_errors_are_distance_and_signed_wrapped_heading():
    poses = np.array([[[3.0, 4.0, np.pi - 0.1]]])
    targets = np.array([[[0.0, 0.0, -np.pi + 0.1]]])
    assert position_error(poses, targets)[0, 0] == pytest.approx(5.0)
    assert heading_error_deg(poses, targets)[0, 0] == pytest.approx(-np.rad2deg(0.2))


def test_solver_statistics_are_table_3():
    solve = np.array([[1.0, 3.0], [2.0, 8.0], [1.0, 1.0]]) * 1e-3
    stats = solver_metrics(solve, np.array([0.01, 0.02, 0.03]))
    assert stats["mean_solve_s"] == pytest.approx(solve.mean())
    assert stats["max_solve_s"] == pytest.approx(8e-3)
    assert stats["std_solve_s"] == pytest.approx(solve.std())
    assert stats["peak_mean_solve_s"] == pytest.approx(5e-3) and stats["peak_step"] == 1
    assert stats["mean_cycle_s"] == pytest.approx(0.02)


def test_goal_is_reached_only_after_the_reference_with_everyone_in_slot():
    t = np.arange(4) * 1.0
    poses = np.zeros((4, 2, 3))
    targets = np.zeros((4, 2, 3))
    poses[:, 0, 0] = [0.0, 8.0, 10.0, 10.0]
    targets[:, 1, 0] = [0.0, 0.0, 2.0, 0.0]  # the follower is out of its slot at t = 2
    step = goal_reached_step(poses, targets, t, 0, np.array([10.0, 0.0]), 1.5, 0.5, 0.5)
    assert step == 3
    assert goal_reached_step(poses, targets, t, 0, np.array([10.0, 0.0]), 5.0, 0.5, 0.5) is None


def test_goal_is_scored_by_the_env_rule_without_time_slack():
    # Everyone in place from the start: the first step at which the reference has ended.
    t = np.arange(4) * 1.0
    poses = np.zeros((4, 2, 3))
    goal = np.zeros(2)
    assert goal_reached_step(poses, poses, t, 0, goal, 2.0, 0.5, 0.5) == 2
    # The env does not terminate a hair before the reference ends, so neither does the score.
    assert goal_reached_step(poses, poses, t, 0, goal, 2.0 + 5e-10, 0.5, 0.5) == 3


def _record(grid: GridMap, poses: np.ndarray, collisions: np.ndarray) -> EpisodeRecord:
    steps, n = collisions.shape
    return EpisodeRecord(
        t=np.arange(steps + 1) * 0.1,
        poses=poses,
        measured=poses,
        targets=poses,
        commands=np.zeros((steps, n, 3)),
        reference=poses[:, 0],
        collisions=collisions,
        rewards=np.zeros((steps, n)),
        act_time=np.full(steps, 1e-3),
        solve_time=np.full((steps, n), np.nan),
        cycle_time=np.full(steps, 1e-3),
        iterations=np.zeros((steps, n), dtype=np.int64),
        grid=grid,
        robot_radius=0.3,
        agents=["a", "b"],
        leader=0,
        layer=np.array([0, 1]),
        branch=np.array([0, 1]),
        goal=np.array([9.0, 9.0]),
        reference_duration=0.2,
        goal_tolerance=0.5,
        slot_tolerance=0.5,
        terminated=False,
    )


def test_a_record_scores_its_collisions_and_clearance():
    occupancy = np.zeros((10, 10), dtype=bool)
    occupancy[5, 5] = True
    poses = np.zeros((3, 2, 3))
    poses[:, 0, :2] = [1.5, 1.5]
    poses[:, 1, :2] = [[3.0, 5.5], [4.8, 5.5], [3.0, 5.5]]  # overlaps the cell at step 1
    collisions = np.array([[0, 0], [0, 1]])
    metrics = _record(GridMap(occupancy), poses, collisions).metrics()
    assert metrics["collisions"] == 1 and metrics["robots"]["b"]["collisions"] == 1
    assert metrics["robots"]["b"]["min_clearance"] == pytest.approx(0.2 - 0.3)  # overlap
    assert metrics["robots"]["a"]["min_clearance"] == pytest.approx(np.hypot(3.5, 3.5) - 0.3)
    assert metrics["min_clearance"] == pytest.approx(-0.1)
    assert metrics["goal_reached"] is False and metrics["time_to_goal_s"] is None
    assert "solver" not in metrics  # NaN solve times: a policy without a solver
    assert metrics["compute_time_per_step_s"] == pytest.approx(1e-3)
    empty = _record(GridMap(np.zeros((10, 10), dtype=bool)), poses, collisions).metrics()
    assert empty["min_clearance"] is None  # no obstacles: JSON-safe
