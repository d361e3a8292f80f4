"""Moving obstacles (issue 12, item 1): discs on waypoint paths, pymunk kinematic bodies that
really collide, sensed in fixed-shape masked slots, declared in data or a file."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

import vform_env
from vform_env import scenarios, vform_v1
from vform_env.moving import MovingObstacle, MovingSet, load_moving, parse_moving

DISC = MovingObstacle(0.8, 0.5, [[20.0, 10.0], [20.0, 30.0]], "bounce")


def test_paths_follow_their_modes_at_constant_speed():
    path = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]]  # 7 units long
    bounce, loop, once = (
        MovingObstacle(0.5, 1.0, path, mode) for mode in ("bounce", "loop", "once")
    )
    late = MovingObstacle(0.5, 1.0, path, "once", start_delay=2.0)
    moving = MovingSet((bounce, loop, once, late))
    position, velocity = moving.state(0.0)
    assert np.allclose(position, 0.0)
    position, velocity = moving.state(5.0)  # 4 along x, then 1 up
    assert np.allclose(position[:3], [4.0, 1.0])
    assert np.allclose(velocity[:3], [0.0, 1.0])
    assert np.allclose(position[3], [3.0, 0.0]) and np.allclose(velocity[3], [1.0, 0.0])
    position, velocity = moving.state(9.0)  # 2 past the end
    assert np.allclose(position[0], [4.0, 1.0]) and np.allclose(velocity[0], [0.0, -1.0])
    # loop: back along the closing edge (4, 3) -> (0, 0), of length 5
    assert np.allclose(position[1], [4.0 - 1.6, 3.0 - 1.2]) and np.isclose(
        np.hypot(*velocity[1]), 1.0
    )
    assert np.allclose(position[2], [4.0, 3.0]) and np.allclose(velocity[2], 0.0)
    # Speed along the path everywhere: centres a small dt apart move speed * dt.
    times = np.linspace(0.0, 30.0, 3001)
    centres = np.array([moving.state(t)[0] for t in times])
    steps = np.hypot(*np.diff(centres, axis=0).transpose(2, 0, 1))
    assert steps[:, 0].max() <= 0.01 + 1e-9


def test_parse_and_load_refuse_bad_input_naming_obstacle_and_field(tmp_path):
    good = {"moving_obstacles": [DISC.as_dict()]}
    assert parse_moving(good)[0].as_dict() == DISC.as_dict()
    assert len(parse_moving([DISC.as_dict(), DISC.as_dict()])) == 2
    cases = {
        "radius": [{"radius": -1, "speed": 1, "waypoints": [[0, 0]]}],
        "mode": [{"radius": 1, "speed": 1, "waypoints": [[0, 0]], "mode": "zigzag"}],
        "waypoints": [{"radius": 1, "speed": 1, "waypoints": [[0, 0, 0]]}],
        "speed": [{"radius": 1, "waypoints": [[0, 0]]}],
        "colour": [{"radius": 1, "speed": 1, "waypoints": [[0, 0]], "colour": "red"}],
    }
    for field, data in cases.items():
        with pytest.raises(ValueError, match=rf"obstacle 0.*{field}") as error:
            parse_moving(data, "f.yaml")
        assert "f.yaml" in str(error.value) and "\n" not in str(error.value)
    path = tmp_path / "people.yaml"
    path.write_text(
        "moving_obstacles:\n  - {radius: 0.8, speed: 0.6, waypoints: [[6, 2], [6, 8]]}\n"
    )
    assert load_moving(path)[0].speed == 0.6
    (tmp_path / "p.json").write_text(json.dumps(good))
    assert load_moving(tmp_path / "p.json")[0].radius == 0.8
    (tmp_path / "bad.yaml").write_text("moving_obstacles: [{radius: 1, speed: [}")
    with pytest.raises(ValueError, match=r"bad\.yaml"):
        load_moving(tmp_path / "bad.yaml")


def test_content_hash_covers_moving_obstacles_and_keeps_old_hashes():
    base = scenarios.get_scenario("cluttered", 0)
    assert base.with_moving(()).content_hash() == base.content_hash()
    one = base.with_moving((DISC,))
    assert one.content_hash() != base.content_hash()
    faster = base.with_moving((MovingObstacle(0.8, 0.6, DISC.waypoints, "bounce"),))
    assert faster.content_hash() != one.content_hash()


def _standing_v_and_a_disc_through_it(speed: float = 0.5):
    """The open scenario's V at rest; a disc driven through robot_0's start position."""
    scenario = scenarios.get_scenario("open", 0)
    env = vform_env.parallel_env(scenario, noise=False)
    start = env.start_poses[0, :2]
    ends = [start - np.array([0.0, 6.0]), start + np.array([0.0, 6.0])]
    disc = MovingObstacle(0.8, speed, ends, "once")
    return vform_env.parallel_env(scenario.with_moving((disc,)), noise=False, max_steps=300)


def test_a_moving_disc_pushes_a_robot_and_the_collision_is_counted():
    env = _standing_v_and_a_disc_through_it()
    observations, infos = env.reset(seed=0)
    zero = {agent: np.zeros(3) for agent in env.agents}
    start = env.true_poses[0].copy()
    collisions, sensed = 0, False
    for _ in range(250):
        observations, _, _, _, infos = env.step(zero)
        collisions += int(infos["robot_0"]["collisions"])
        sensed |= bool(infos["robot_0"]["moving_mask"].any())
        centre = env.moving_obstacle_positions[0]
        # Kinematic: never pushed off its path; it pushes the robot out of its way.
        assert np.isclose(centre[0], start[0])
        gap = np.hypot(*(env.true_poses[0, :2] - centre)) - 0.8 - env.config.robot_radius
        # The robot's velocity is its command (zero) at every substep, so only the contact's
        # position correction moves it: it lags by about the disc's travel in one substep.
        substep = 0.5 * env.config.dt / env.config.physics_substeps
        assert gap > -2 * substep
    assert collisions >= 1 and sensed
    assert infos["robot_0"]["collisions_total"] >= 1
    assert np.hypot(*(env.true_poses[0, :2] - start[:2])) > 0.1  # it was shoved


def test_sensed_slots_are_fixed_shape_masked_nearest_first_and_in_observations():
    scenario = scenarios.get_scenario("open", 0)
    env = vform_v1.parallel_env(scenario, noise=False)
    x, y = env.start_poses[0, :2]
    discs = tuple(
        MovingObstacle(0.5, 0.0, [[x + d, y]]) for d in (2.5, 1.5, 30.0)
    )  # two in range, one far
    env = vform_v1.parallel_env(
        scenario.with_moving(discs), noise=False, max_moving=3, obs_moving=2
    )
    assert env.observation_space("robot_0").shape == (44 + 12,)
    observations, infos = env.reset(seed=0)
    info = infos["robot_0"]
    assert info["moving_position"].shape == (3, 2) and info["moving_mask"].tolist() == [
        True,
        True,
        False,
    ]
    assert np.allclose(info["moving_position"][:2, 0] - x, [1.5, 2.5])  # nearest first
    assert np.all(info["moving_position"][2] == 0) and info["moving_radius"][2] == 0
    for agent in env.possible_agents:
        assert env.observation_space(agent).contains(observations[agent])
        assert infos[agent]["moving_radius"].shape == (3,)
    # The observation's moving slots: body-frame offsets, radius, mask.
    block = observations["robot_0"][9 + 4 * env.max_neighbours + 3 * env.config.obs_obstacles :][
        :12
    ].reshape(2, 6)
    heading = env.start_poses[0, 2]
    rel = np.array([1.5, 0.0])
    body = [np.cos(heading) * rel[0], -np.sin(heading) * rel[0]]
    assert np.allclose(block[0, :2], body, atol=1e-5)
    assert np.allclose(block[:, 4:], [[0.5, 1.0], [0.5, 1.0]])


def test_obs_moving_is_checked_at_construction():
    with pytest.raises(ValueError, match="obs_moving"):
        vform_env.parallel_env("open", max_moving=2, obs_moving=3)


def test_a_copy_mid_contact_with_a_moving_disc_steps_identically():
    env = _standing_v_and_a_disc_through_it()
    env.reset(seed=0)
    zero = {agent: np.zeros(3) for agent in env.agents}
    for _ in range(120):  # into the contact
        env.step(zero)
    clone = copy.deepcopy(env)
    for _ in range(30):
        a, b = env.step(zero), clone.step(zero)
        for agent in env.possible_agents:
            assert np.array_equal(a[0][agent], b[0][agent])
            assert a[4][agent]["collisions"] == b[4][agent]["collisions"]
    assert np.array_equal(env.true_poses, clone.true_poses)
