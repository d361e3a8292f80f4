import copy
import gc
import subprocess
import sys
import weakref

import numpy as np
import pytest

from vform_env import world as world_module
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


# -- copies: a checkpoint plus a replayed log, rebased at quiet moments ----------------------
def _busy_world(rebase_after: int = 1024) -> World:
    """Five robots among a wall and two blocks, some starting in contact."""
    occupancy = np.zeros((20, 30), dtype=bool)
    occupancy[:, 15] = True
    occupancy[5:8, 5:9] = True
    occupancy[12:14, 10:12] = True
    poses = [[14.6, 10.0, 0.0], [14.6, 10.7, 0.3], [12.0, 10.3, 1.0], [7, 9, 0], [7, 4, 0]]
    return World(GridMap(occupancy), np.array(poses), 0.3, 0.1, 4, rebase_after=rebase_after)


def _commands(steps: int, seed: int = 0, press: bool = True) -> np.ndarray:
    commands = np.random.default_rng(seed).uniform(-1.2, 1.2, (steps, 5, 3))
    if press:
        commands[:, :2, 0] = 1.0  # robot_0 and robot_1 keep pressing on the wall
    return commands


def _world_state(world: World) -> list:
    return [world.poses, world.velocities, world.touching]


def _assert_same_steps(a: World, b: World, commands: np.ndarray) -> int:
    """Steps both; every pose, velocity and contact must agree bit for bit."""
    contacts = 0
    for command in commands:
        ca, cb = a.step(command, a.poses[:, 2]), b.step(command, b.poses[:, 2])
        for field in ("obstacle", "robot", "touching"):
            assert np.array_equal(getattr(ca, field), getattr(cb, field)), field
        for x, y in zip(_world_state(a), _world_state(b), strict=True):
            assert np.array_equal(x, y)
        contacts += int(ca.obstacle.sum() + ca.robot.sum())
    return contacts


@pytest.mark.parametrize("rebase_after", [1024, 7])
def test_a_copy_made_mid_contact_steps_bit_identically(rebase_after):
    world = _busy_world(rebase_after)
    commands = _commands(240)
    commands[:40] = _commands(40, seed=2, press=False)  # free motion first: quiet moments
    for command in commands[:90]:
        world.step(command, world.poses[:, 2])
    assert world.touching.any()  # pymunk holds bias velocities and cached impulses now
    if rebase_after < 90:
        assert world.replay_steps < 90  # the copy starts from a rebased checkpoint
    clone = copy.deepcopy(world)
    for x, y in zip(_world_state(world), _world_state(clone), strict=True):
        assert np.array_equal(x, y)
    assert _assert_same_steps(world, clone, commands[90:]) > 0


def test_rebasing_at_quiet_moments_changes_no_trajectory_and_bounds_the_log():
    rebasing, plain = _busy_world(rebase_after=1), _busy_world(rebase_after=10**9)
    commands = _commands(1500, seed=1, press=False)  # contacts begin and end
    longest = contacts = 0
    for command in commands:
        # A rebase needs pymunk's contact cache to be empty: checked against pymunk itself.
        if rebasing._quiet():
            assert not rebasing.space._get_arbiters()
        contacts += _assert_same_steps(rebasing, plain, command[None])
        longest = max(longest, rebasing.replay_steps)
    assert contacts > 20
    assert plain.replay_steps == len(commands)
    assert longest < len(commands) // 10  # rebased many times, not just once at the start


def test_a_world_moved_outside_step_refuses_to_be_copied():
    world = _busy_world()
    world.step(_commands(1)[0], world.poses[:, 2])
    world.bodies[3].position = (3.0, 3.0)
    with pytest.raises(RuntimeError, match=r"changed other than by World\.step"):
        copy.deepcopy(world)


def test_rebase_after_must_be_positive():
    with pytest.raises(ValueError, match="rebase_after"):
        _busy_world(rebase_after=0)


def test_a_rebuild_moves_the_same_box_shapes_into_the_new_space():
    world = _busy_world(rebase_after=1)
    boxes = {id(s) for s in world.space.shapes if s.collision_type == 2}
    assert len(boxes) == world.num_obstacle_shapes
    space = world.space
    commands = _commands(300, seed=3, press=False)
    for command in commands:
        world.step(command, world.poses[:, 2])
        if world.space is not space:
            break
    assert world.space is not space  # rebuilt at a quiet moment
    moved = [s for s in world.space.shapes if s.collision_type == 2]
    assert {id(s) for s in moved} == boxes and len(moved) == world.num_obstacle_shapes
    assert not [s for s in space.shapes if s.collision_type == 2]  # the old space let go


def test_rebase_after_defaults_to_1024_steps_on_small_maps():
    assert _busy_world(rebase_after=None).rebase_after == 1024
    assert _busy_world(rebase_after=7).rebase_after == 7


# -- obstacle shapes: reused from the map's pool by the next World ---------------------------
def _world_on(grid: GridMap, rebase_after: int = 1024) -> World:
    poses = [[14.6, 10.0, 0.0], [14.6, 10.7, 0.3], [12.0, 10.3, 1.0], [7, 9, 0], [7, 4, 0]]
    return World(grid, np.array(poses), 0.3, 0.1, 4, rebase_after=rebase_after)


def _box_ids(world: World) -> set:
    return {id(s) for s in world.space.shapes if s.collision_type == 2}


def test_a_dropped_world_is_freed_at_once_and_leaves_its_shapes_to_the_next():
    grid = _busy_world().grid
    first = _world_on(grid)
    boxes, gone = _box_ids(first), weakref.ref(first)
    for command in _commands(30):
        first.step(command, first.poses[:, 2])
    gc.disable()  # freed by its reference count, with no collection to wait for
    try:
        del first
        assert gone() is None
        second = _world_on(grid)
    finally:
        gc.enable()
    assert _box_ids(second) == boxes  # the same shape objects, in a new space
    assert all(s.space is second.space for s in second.space.shapes)


def test_worlds_alive_together_never_share_a_shape():
    grid = _busy_world().grid
    worlds = [_world_on(grid) for _ in range(3)]
    worlds.append(copy.deepcopy(worlds[0]))
    ids = [_box_ids(world) for world in worlds]
    assert all(len(i) == worlds[0].num_obstacle_shapes for i in ids)
    assert len(set().union(*ids)) == len(worlds) * worlds[0].num_obstacle_shapes


def test_a_world_on_reused_shapes_steps_bit_identically_to_one_on_fresh_shapes():
    grid = _busy_world().grid
    used = _world_on(grid, rebase_after=5)
    for command in _commands(200, seed=4):  # contacts, rebuilds of the space
        used.step(command, used.poses[:, 2])
    boxes = _box_ids(used)
    del used
    reused = _world_on(grid)
    fresh = _world_on(GridMap(grid.occupancy, grid.resolution, grid.origin))
    assert _box_ids(reused) == boxes and not _box_ids(fresh) & boxes
    assert _assert_same_steps(reused, fresh, _commands(240, seed=5)) > 0


def test_the_direct_chipmunk_path_steps_bit_identically_to_pymunks_public_api(monkeypatch):
    """World.step calls Chipmunk through pymunk's cffi library where pymunk has the private
    state it reads (world.DIRECT); the public API is the fallback. Same physics, bit for bit,
    with contacts (the callbacks fire inside cpSpaceStep either way)."""
    assert world_module.DIRECT  # the pinned pymunk has it: the fast path is the one tested
    grid = _busy_world().grid
    direct = _world_on(grid)
    monkeypatch.setattr(world_module, "DIRECT", False)
    public = _world_on(GridMap(grid.occupancy, grid.resolution, grid.origin))
    assert direct._direct and not public._direct
    hits = 0
    for command in _commands(240, seed=6):
        a = direct.step(command, direct.poses[:, 2])
        b = public.step(command, public.poses[:, 2])
        assert np.array_equal(a.obstacle, b.obstacle) and np.array_equal(a.robot, b.robot)
        assert np.array_equal(direct.poses, public.poses)
        assert np.array_equal(direct.velocities, public.velocities)
        hits += int(a.obstacle.sum() + a.robot.sum())
    assert hits > 0


def test_a_world_alive_at_exit_does_not_crash_the_interpreter():
    """A World still reachable when modules are torn down (here through a function of
    ``__main__`` patched into its class) is emptied at exit, so pymunk never frees a space
    with bodies in it after cffi's callbacks are gone (a segfault before)."""
    script = (
        "import vform_env, vform_env.world as w\n"
        "def advance(self, *a): return advance.original(self, *a)\n"
        "advance.original, w.World.advance = w.World.advance, advance\n"
        "env = vform_env.parallel_env('paper')\n"
        "env.reset(seed=0)\n"
        "env.step({a: [0.1, 0.0, 0.0] for a in env.agents})\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-500:]
    assert "def_extern" not in done.stderr
