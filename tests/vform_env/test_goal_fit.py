"""A V that can always finish (issue 15, item 3): the end pose of the V is fitted so that no
slot at the goal lies within ``r_obs`` of an obstacle (:mod:`vform_env.goal_fit`), and
``goal_heading`` makes the V end facing a given way."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import vform_env
from controllers.policy import DMPCPolicy
from vform_env import goal_fit, scenarios, suites
from vform_env.gridmap import GridMap
from vform_env.scenario import Scenario
from vform_env.trajectory import resample_polyline, time_parameterize, truncate_polyline
from vform_model.formation import FormationSpec


def _wall_map(wall_row: int = 29) -> np.ndarray:
    """70 x 40 cells, a wall from ``wall_row`` up over the goal area: the left wing tip of a
    V arriving at (60, 25) heading east ends 1.7 from it."""
    grid = np.zeros((40, 70), dtype=bool)
    grid[wall_row:, 40:] = True
    return grid


def _wall(**kwargs) -> Scenario:
    return scenarios.from_grid(_wall_map(), (6.0, 20.0), (60.0, 25.0), name="wall", **kwargs)


def _slot_gaps(scenario: Scenario, fit: goal_fit.GoalFit, formation=None) -> np.ndarray:
    """Distance of each slot at the fitted end pose to the nearest occupied cell centre."""
    slots = (formation or scenario.flown_formation).build().slot_poses(np.array(fit.end_pose))
    centres, found = scenario.grid.nearest_cells(slots[:, :2], 1)
    assert scenario.grid.contains(slots[:, :2]).all()
    return np.where(found[:, 0], np.hypot(*(centres[:, 0] - slots[:, :2]).T), np.inf)


def _finishes(env) -> bool:
    """Whether the DMPC brings the formation to the goal before the episode is truncated."""
    policy = DMPCPolicy.from_env(env)
    observations, infos = env.reset(seed=0)
    policy.reset()
    while env.agents:
        observations, _, terminations, _, infos = env.step(policy.act(observations, infos))
        if all(terminations.values()):
            return True
    return False


def test_slots_against_a_wall_are_moved_reported_and_the_episode_ends():
    scenario = _wall()
    fit = scenario.goal_fit
    assert fit.changed and fit.blocked == (0,)  # the left wing tip
    assert {robot for robot, _ in fit.moved} >= set(fit.blocked)
    assert all(distance > 0 for _, distance in fit.moved)
    assert abs(fit.heading_change_deg) <= goal_fit.MAX_HEADING_CHANGE_DEG
    assert (_slot_gaps(scenario, fit) > fit.obstacle_radius).all()
    report = fit.as_dict()
    assert report["blocked"] == ["robot_0"] and "robot_0" in report["moved"]
    # The reference ends at the fitted pose, facing its heading.
    reference = scenario.reference()
    assert np.allclose(reference.goal[:2], fit.end_pose[:2])
    assert np.cos(reference.goal[2] - fit.end_pose[2]) == pytest.approx(1.0)
    assert np.allclose(scenario.goal, fit.end_pose[:2])
    assert _finishes(vform_env.parallel_env(scenario, noise=False))


def test_the_nine_robot_paper_v_finishes_at_the_goal():
    formation = FormationSpec(num_robots=9)
    scenario = scenarios.get_scenario("paper", formation=formation)
    fit = scenario.goal_fit
    # The wing tips' nominal slots lie against the map's top and right walls.
    assert fit.changed and set(fit.blocked) == {0, 8}
    assert {robot for robot, _ in fit.moved} >= {0, 8}
    assert (_slot_gaps(scenario, fit) > fit.obstacle_radius).all()
    env = vform_env.parallel_env(scenario)
    assert np.allclose(env.reference.goal[:2], fit.end_pose[:2])
    assert _finishes(env)


def test_goal_heading_is_the_reference_final_heading_and_the_turn_keeps_the_limits():
    scenario = _wall(goal_heading=90.0)
    fit = scenario.goal_fit
    assert not fit.changed  # facing north the wings hang south, clear of the wall
    v_max, w_max = 1.0, np.pi / 4
    reference = scenario.reference(v_max=v_max, w_max=w_max)
    assert np.cos(reference.goal[2] - np.pi / 2) == pytest.approx(1.0)
    # The turn is in place at the goal, slow enough for the wing tips.
    turning = reference.t > reference.t[np.flatnonzero(reference.speed > 0)[-1]]
    assert np.allclose(reference.poses[turning, :2], reference.goal[:2])
    times = np.linspace(0.0, reference.duration, 20000)
    yaw_rate = np.gradient(reference.sample(times)[:, 2], times)
    reach = np.hypot(*scenario.formation.build().offsets.T).max()
    assert np.abs(yaw_rate).max() <= w_max
    assert (reach * np.abs(yaw_rate[times > reference.t[turning][0]])).max() <= v_max
    assert scenario.content_hash() != _wall().content_hash()


def test_the_fit_searches_around_the_goal_heading():
    # Facing east the left wing tip is against the wall, as without a heading.
    fit = _wall(goal_heading=0.0).goal_fit
    assert fit.changed and fit.blocked == (0,)
    turned = np.rad2deg(fit.end_pose[2] - fit.nominal_pose[2])
    assert turned == pytest.approx(fit.heading_change_deg)
    assert fit.final_heading == pytest.approx(fit.end_pose[2])


def test_a_v_that_fits_nowhere_is_refused_in_one_line():
    # Facing south, both wings point into the wall, and turning or backing off cannot help.
    with pytest.raises(ValueError, match="cannot finish") as caught:
        _wall(goal_heading=-90.0)
    message = str(caught.value)
    assert "\n" not in message
    assert "'wall'" in message and "(60.00, 25.00)" in message
    assert "robot_0" in message and "robot_4" in message


def test_the_fit_is_deterministic_and_survives_pickling():
    first, second = _wall(), _wall()
    assert first.goal_fit == second.goal_fit
    assert first.content_hash() == second.content_hash()
    loaded = pickle.loads(pickle.dumps(first))
    assert loaded.goal_fit == first.goal_fit
    assert loaded.content_hash() == first.content_hash()
    assert first.with_moving(()).goal_fit == first.goal_fit


def test_frozen_suites_need_no_fit():
    for entry in suites.suite("smoke"):
        assert not suites.build(entry).goal_fit.changed, entry.label


def test_another_v_is_fitted_for_itself():
    """The env may fly another V than the scenario's (``num_robots``): its reference ends
    where that V fits."""
    scenario = scenarios.get_scenario("paper")
    assert not scenario.goal_fit.changed
    nine = FormationSpec(num_robots=9)
    fit = scenario.fit_for(nine)
    assert fit.changed and (_slot_gaps(scenario, fit, nine) > fit.obstacle_radius).all()
    env = vform_env.parallel_env(scenario, num_robots=9)
    assert np.allclose(env.reference.goal[:2], fit.end_pose[:2])
    # A wider r_obs keeps the slots farther out.
    wide = scenario.fit_for(nine, obstacle_radius=3.5)
    assert (_slot_gaps(scenario, wide, nine) > 3.5).all()


def test_from_grid_scales_its_defaults_with_the_length_scale():
    scale = 0.25
    grid = GridMap(_wall_map(), resolution=scale)
    scenario = scenarios.from_grid(grid, (1.5, 5.0), (15.0, 6.25), length_scale=scale)
    assert scenario.length_scale == scale
    assert scenario.nominal_speed == pytest.approx(0.5 * scale)
    assert scenario.flown_formation.spacing == pytest.approx(2.0 * scale)
    fit = scenario.goal_fit
    assert fit.obstacle_radius == pytest.approx(2.5 * scale)
    # The same task as the unscaled wall, in smaller units: the same fit.
    assert fit.blocked == _wall().goal_fit.blocked
    assert fit.heading_change_deg == _wall().goal_fit.heading_change_deg


def test_truncation_and_the_final_turn():
    path = resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), 0.1)
    short = truncate_polyline(path, 7.25)
    assert np.allclose(short[-1], [7.25, 0.0]) and np.all(np.diff(short[:, 0]) > 0)
    plain = time_parameterize(path)
    assert time_parameterize(path, final_heading=0.0).duration == plain.duration
    turned = time_parameterize(path, final_heading=np.pi / 2, follower_offsets=[[-3.0, 3.0]])
    assert turned.duration > plain.duration
    assert np.allclose(turned.goal, [10.0, 0.0, np.pi / 2])
    assert np.allclose(turned.velocity(turned.duration + 1.0), 0.0)
