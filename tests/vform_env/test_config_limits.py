"""Configurations that would break the physics or exhaust memory fail at construction."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import vform_env
from vform_env.config import (
    MAX_DT,
    MAX_OBSTACLE_SLOTS,
    MAX_PHYSICS_SUBSTEPS,
    MAX_REFERENCE_HORIZON,
    MAX_ROBOTS,
    MAX_STEPS,
    MIN_DT,
    EnvConfig,
)
from vform_env.gridmap import GridMap
from vform_env.world import World


@pytest.mark.parametrize(
    ("overrides", "names"),
    [
        # Tunnelling: sqrt(2) * 10 * 1 / 1 = 14 map units per substep against a 0.3 radius.
        ({"v_max": 10.0, "dt": 1.0, "physics_substeps": 1}, ("physics_substeps", "v_max", "dt")),
        ({"robot_radius": 0.01}, ("physics_substeps", "robot_radius")),
        ({"physics_substeps": MAX_PHYSICS_SUBSTEPS + 1}, ("physics_substeps",)),
        ({"physics_substeps": 10**12}, ("physics_substeps",)),
        ({"dt": MAX_DT * 1.01, "physics_substeps": 1000}, ("dt",)),
        ({"dt": 1e-9}, ("dt",)),
        ({"max_steps": MAX_STEPS + 1}, ("max_steps",)),
        ({"extra_time": 1e300}, ("extra_time",)),
        ({"reference_horizon": MAX_REFERENCE_HORIZON + 1}, ("reference_horizon",)),
        ({"obs_obstacles": MAX_OBSTACLE_SLOTS + 1}, ("obs_obstacles",)),
        ({"max_obstacles": 10**9}, ("max_obstacles",)),
        ({"num_robots": MAX_ROBOTS + 1}, ("num_robots",)),
        ({"obs_radius": 8.0}, ("obs_radius", "obstacle_filter_radius")),
        ({"obs_reach": 1e308}, ("obs_reach",)),
        ({"obstacle_filter_radius": 3.0}, ("obs_radius", "obstacle_filter_radius")),
        ({"safety_radius": 7.0}, ("safety_radius", "obstacle_filter_radius")),
        ({"v_max": 10**400}, ("v_max",)),
        ({"extra_time": 10**400}, ("extra_time",)),
        ({"sensing_radius": float("inf")}, ("sensing_radius",)),
        ({"dt": True}, ("dt",)),
    ],
    ids=lambda value: str(value)[:40],
)
def test_limits_are_refused_at_construction_naming_the_field(overrides, names):
    with pytest.raises(ValueError) as exc_info:
        EnvConfig(**overrides)
    message = str(exc_info.value)
    assert "\n" not in message and len(message) < 400
    for name in names:
        assert name in message


def test_limits_themselves_are_accepted():
    EnvConfig(physics_substeps=MAX_PHYSICS_SUBSTEPS, dt=MAX_DT, v_max=0.02)
    EnvConfig(dt=MIN_DT, extra_time=MAX_STEPS * MIN_DT)
    EnvConfig(
        max_steps=MAX_STEPS,
        reference_horizon=MAX_REFERENCE_HORIZON,
        obs_obstacles=MAX_OBSTACLE_SLOTS,
        max_obstacles=MAX_OBSTACLE_SLOTS,
        num_robots=MAX_ROBOTS,
    )
    # Equal radii are fine: nothing is cut.
    EnvConfig(obs_radius=5.0, obstacle_filter_radius=5.0, safety_radius=5.0)


@settings(max_examples=60, deadline=None)
@given(
    v_max=st.floats(0.05, 20.0),
    dt=st.floats(MIN_DT, MAX_DT),
    radius=st.floats(0.05, 2.0),
    substeps=st.integers(1, MAX_PHYSICS_SUBSTEPS),
)
def test_tunnelling_bound_and_its_hint(v_max, dt, radius, substeps):
    step = math.sqrt(2.0) * v_max * dt / substeps
    try:
        EnvConfig(v_max=v_max, dt=dt, robot_radius=radius, physics_substeps=substeps)
    except ValueError as exc:
        assert step >= radius
        hint = int(str(exc).split("physics_substeps >= ")[1].split()[0])
        assert math.sqrt(2.0) * v_max * dt / hint < radius
        if hint <= MAX_PHYSICS_SUBSTEPS:  # the advice it gives is accepted
            EnvConfig(v_max=v_max, dt=dt, robot_radius=radius, physics_substeps=hint)
    else:
        assert step < radius


def _wall_crossings(substeps: int) -> int:
    """Robots driven at 1.5 map units / s into a one-cell wall for 2 s: how many got through."""
    occupancy = np.zeros((6, 12), dtype=bool)
    occupancy[:, 6] = True  # x in [6, 7)
    poses = np.array([[4.5, 1.5 + k, 0.0] for k in range(4)])
    world = World(GridMap(occupancy), poses, robot_radius=0.3, dt=1.0, substeps=substeps)
    commands = np.tile([1.5, 0.0, 0.0], (4, 1))
    for _ in range(2):
        world.step(commands, world.poses[:, 2])
    return int((world.poses[:, 0] > 7.0).sum())


def test_the_bound_is_what_keeps_robots_out_of_walls():
    # 1.5 map units per substep (beyond the 0.3 radius) jumps the wall; 50 substeps
    # (0.03 per substep) stops every robot at it.
    assert _wall_crossings(1) > 0
    assert _wall_crossings(50) == 0
    with pytest.raises(ValueError, match="physics_substeps"):
        EnvConfig(v_max=1.5, dt=1.0, physics_substeps=1)


def test_env_refuses_radii_it_would_silently_cut():
    with pytest.raises(ValueError, match="obs_radius"):
        vform_env.parallel_env("cluttered", obs_radius=9.0)
    env = vform_env.parallel_env(
        "cluttered", obs_radius=4.0, obstacle_filter_radius=4.0, safety_radius=3.0
    )
    assert env.config.obstacle_filter_radius == 4.0


def test_a_reference_longer_than_any_episode_is_refused_before_it_is_tabulated():
    # nominal_speed 1e-9: ~10^12 control steps, whose table would take terabytes.
    import dataclasses
    import time

    import vform_env
    from vform_env import scenarios

    slow = dataclasses.replace(scenarios.get_scenario("open", 0), nominal_speed=1e-9)
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"reference takes .* more than MAX_STEPS .* raise"):
        vform_env.parallel_env(slow, max_steps=5)
    assert time.perf_counter() - start < 5  # refused, not allocated
