import numpy as np
import pytest

from vform_env.gridmap import GridMap
from vform_env.world import World, merge_cells


def test_merge_cells_covers_exactly_the_occupied_cells():
    rng = np.random.default_rng(3)
    occupancy = rng.random((40, 50)) < 0.3
    occupancy[10:20, 5:30] = True
    rectangles = merge_cells(occupancy)
    covered = np.zeros_like(occupancy, dtype=int)
    for row0, col0, row1, col1 in rectangles:
        covered[row0:row1, col0:col1] += 1
    assert np.array_equal(covered, occupancy.astype(int))
    assert len(rectangles) < occupancy.sum()


def _wall_world(poses):
    occupancy = np.zeros((20, 30), dtype=bool)
    occupancy[:, 15] = True  # a one-cell wall, x in [15, 16]
    return World(GridMap(occupancy), np.asarray(poses, float), robot_radius=0.3, dt=0.1, substeps=4)


def test_full_speed_into_a_one_cell_wall_is_stopped_and_counted():
    world = _wall_world([[10.0, 10.0, 0.0]])
    total = 0
    for _ in range(150):
        contacts = world.step(np.array([[1.0, 0.0, 0.0]]), world.poses[:, 2])
        total += int(contacts.obstacle.sum())
    x, y, _ = world.poses[0]
    assert x < 15.0 - 0.25  # the disc's edge stays at the wall's face, within a small push-in
    assert x > 14.5
    assert total >= 1
    assert contacts.touching[0]


def test_diagonal_full_speed_never_tunnels():
    world = _wall_world([[14.0, 3.0, np.pi / 4]])
    for _ in range(100):
        world.step(np.array([[1.0, 0.0, 0.0]]), world.poses[:, 2])
        assert world.poses[0, 0] < 15.0


def test_robots_collide_with_each_other():
    world = World(
        GridMap(np.zeros((10, 10), dtype=bool)),
        np.array([[3.0, 5.0, 0.0], [6.0, 5.0, np.pi]]),
        robot_radius=0.3,
        dt=0.1,
        substeps=4,
    )
    hits = np.zeros(2, dtype=int)
    for _ in range(30):
        contacts = world.step(np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), world.poses[:, 2])
        hits += contacts.robot
    assert hits.tolist() == [1, 1]
    gap = np.hypot(*(world.poses[0, :2] - world.poses[1, :2]))
    assert gap > 0.5  # two discs pushing head-on sink in by less than a sixth of a radius


def test_free_motion_follows_omni_kinematics():
    world = World(
        GridMap(np.zeros((50, 50), dtype=bool)),
        np.array([[25.0, 25.0, 0.0]]),
        robot_radius=0.3,
        dt=0.1,
        substeps=4,
    )
    command = np.array([[0.6, -0.3, np.pi / 4]])
    pose = np.array([25.0, 25.0, 0.0])
    h = 0.025
    for _ in range(20):
        world.step(command, world.poses[:, 2])
        for _ in range(4):  # the same substeps, by hand
            c, s = np.cos(pose[2]), np.sin(pose[2])
            pose = pose + h * np.array([c * 0.6 + s * 0.3, s * 0.6 - c * 0.3, np.pi / 4])
    assert np.allclose(world.poses[0], pose, atol=1e-9)
    assert world.poses[0, 2] == pytest.approx(20 * 0.1 * np.pi / 4)
