"""Tests of the leader's path planner: inflation, A*, CHOMP and the time-parameterised reference."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.ndimage import distance_transform_edt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from vform_env.gridmap import GridMap
from vform_env.planning import (
    AStarPath,
    ChompConfig,
    NoPathError,
    PlannedPath,
    astar,
    chomp,
    inflate,
    obstacle_distance,
    plan_path,
    plan_reference,
    raw_polyline,
    resample_count,
)
from vform_env.planning_chomp import _bilinear, _Problem, _signed_field

V_OFFSETS = np.array([[-1.41, 1.41], [-2.83, 2.83], [-1.41, -1.41], [-2.83, -2.83]])


# -- helpers ---------------------------------------------------------------------------------
def rect_map(seed: int, rows: int, cols: int, fraction: float = 0.2, keep_free=()) -> np.ndarray:
    """Random rectangles until ``fraction`` is occupied; ``keep_free`` cells are cleared."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((rows, cols), dtype=bool)
    while occ.mean() < fraction:
        h, w = rng.integers(1, 7, 2)
        r, c = rng.integers(0, rows), rng.integers(0, cols)
        occ[r : r + h, c : c + w] = True
    for r0, r1, c0, c1 in keep_free:
        occ[r0:r1, c0:c1] = False
    return occ


def grid_graph(blocked: np.ndarray, resolution: float = 1.0):
    """The 8-connected, no-corner-cutting graph over free cells, as a sparse matrix."""
    rows, cols = blocked.shape
    free = ~blocked
    src, dst, weight = [], [], []
    index = np.arange(rows * cols).reshape(rows, cols)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == dc == 0:
                continue
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            ok = free[r0:r1, c0:c1] & free[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
            if dr and dc:
                ok &= free[r0 + dr : r1 + dr, c0:c1] & free[r0:r1, c0 + dc : c1 + dc]
            src.append(index[r0:r1, c0:c1][ok])
            dst.append(index[r0 + dr : r1 + dr, c0 + dc : c1 + dc][ok])
            step = np.sqrt(2.0) if dr and dc else 1.0
            weight.append(np.full(ok.sum(), step * resolution))
    n = rows * cols
    src, dst, weight = (np.concatenate(a) for a in (src, dst, weight))
    return coo_matrix((weight, (src, dst)), shape=(n, n)).tocsr()


def dijkstra_length(blocked, start, goal, resolution=1.0) -> float:
    cols = blocked.shape[1]
    dist = dijkstra(grid_graph(blocked, resolution), indices=start[0] * cols + start[1])
    return float(dist[goal[0] * cols + goal[1]])


def brute_inflate(occ: np.ndarray, clearance: float, resolution: float = 1.0) -> np.ndarray:
    occupied = np.argwhere(occ) * resolution
    cells = np.argwhere(np.ones_like(occ)) * resolution
    if not len(occupied):
        return occ.copy()
    d = np.min(np.linalg.norm(cells[:, None] - occupied[None], axis=-1), axis=1)
    return occ | (d.reshape(occ.shape) < clearance - 1e-9)


def centre_distance(grid: GridMap, points: np.ndarray) -> np.ndarray:
    """Distance to the nearest occupied centre, computed independently of the planner."""
    tree = cKDTree(grid.occupied_centres)
    return tree.query(points)[0]


def check_grid_path(path: AStarPath, blocked: np.ndarray, start, goal) -> None:
    cells = path.cells
    assert tuple(cells[0]) == tuple(start) and tuple(cells[-1]) == tuple(goal)
    step = np.diff(cells, axis=0)
    assert np.all(np.abs(step).max(axis=1) == 1), "consecutive cells must be 8-neighbours"
    assert not blocked[cells[:, 0], cells[:, 1]].any(), "path enters an inflated cell"
    diagonal = np.all(step != 0, axis=1)
    here = cells[:-1][diagonal]
    move = step[diagonal]
    assert not blocked[here[:, 0] + move[:, 0], here[:, 1]].any(), "corner cut"
    assert not blocked[here[:, 0], here[:, 1] + move[:, 1]].any(), "corner cut"
    expected = np.sum(np.where(diagonal, np.sqrt(2.0), 1.0))
    assert path.length == pytest.approx(expected, rel=1e-12)


def sum_sq_second_diff(points: np.ndarray) -> float:
    return float(np.sum(np.diff(points, 2, axis=0) ** 2))


def turning_curvature(points: np.ndarray) -> np.ndarray:
    seg = np.diff(points, axis=0)
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    return np.abs(np.diff(heading)) / (0.5 * (np.hypot(*seg[1:].T) + np.hypot(*seg[:-1].T)))


@pytest.fixture(scope="module")
def cluttered() -> GridMap:
    occ = rect_map(3, 60, 60, 0.2, keep_free=[(0, 6, 0, 6), (54, 60, 54, 60)])
    return GridMap(occ)


# -- inflate ---------------------------------------------------------------------------------
@pytest.mark.parametrize("clearance", [0.0, 0.7, 1.0, np.sqrt(2.0), 1.5, 2.0, 2.9])
@pytest.mark.parametrize("resolution", [1.0, 0.25])
def test_inflate_matches_brute_force(clearance, resolution):
    occ = np.random.default_rng(0).random((17, 13)) < 0.1
    grid = GridMap(occ, resolution)
    got = inflate(grid, clearance * resolution)
    np.testing.assert_array_equal(got, brute_inflate(occ, clearance * resolution, resolution))
    assert got.dtype == bool


def test_inflate_zero_is_occupancy_and_empty_map_stays_free():
    occ = np.random.default_rng(1).random((9, 9)) < 0.3
    np.testing.assert_array_equal(inflate(GridMap(occ), 0.0), occ)
    assert not inflate(GridMap(np.zeros((5, 5), bool)), 3.0).any()
    with pytest.raises(ValueError, match="clearance"):
        inflate(GridMap(occ), -1.0)


# -- A* --------------------------------------------------------------------------------------
def test_astar_open_map_octile_length_and_world_points():
    grid = GridMap(np.zeros((10, 12), bool), resolution=0.5, origin=(-1.0, 2.0))
    start, goal = (-0.75, 2.25), (-1.0 + 5 * 0.5 + 0.25, 2.0 + 3 * 0.5 + 0.25)  # cells (0,0), (3,5)
    path = astar(grid, start, goal)
    assert path.length == pytest.approx(0.5 * (3 * np.sqrt(2.0) + 2), rel=1e-12)
    np.testing.assert_allclose(path.points, grid.cell_centre(path.cells[:, 0], path.cells[:, 1]))
    assert path.cells.dtype.kind == "i" and path.cells.shape[1] == 2


def test_astar_same_cell_is_a_single_cell():
    path = astar(GridMap(np.zeros((4, 4), bool)), (1.2, 1.3), (1.8, 1.9))
    assert path.cells.tolist() == [[1, 1]] and path.length == 0.0


def test_astar_does_not_cut_corners():
    occ = np.array([[0, 1], [1, 0]], dtype=bool)
    with pytest.raises(NoPathError):
        astar(GridMap(occ), (0.5, 0.5), (1.5, 1.5))


@pytest.mark.parametrize("seed", range(40))
def test_astar_length_equals_dijkstra(seed):
    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(5, 25, 2)
    occ = rng.random((rows, cols)) < rng.uniform(0.05, 0.35)
    resolution = float(rng.choice([1.0, 0.5]))
    clearance = float(rng.choice([0.0, 1.0, 1.5])) * resolution
    grid = GridMap(occ, resolution)
    blocked = inflate(grid, clearance)
    free = np.argwhere(~blocked)
    # Every seed's map keeps free cells at its clearance; fewer would mean inflation broke.
    assert len(free) >= 2, "inflation left fewer than two free cells"
    for _ in range(5):
        s, g = free[rng.choice(len(free), 2, replace=False)]
        expected = dijkstra_length(blocked, s, g, resolution)
        start, goal = grid.cell_centre(*s), grid.cell_centre(*g)
        if np.isinf(expected):
            with pytest.raises(NoPathError):
                astar(grid, start, goal, clearance)
            continue
        path = astar(grid, start, goal, clearance)
        assert path.length == pytest.approx(expected, rel=1e-9, abs=1e-12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    occ=arrays(
        bool,
        st.tuples(st.integers(2, 12), st.integers(2, 12)),
        elements=st.sampled_from([False, False, False, True]),
    ),
    clearance=st.sampled_from([0.0, 1.0, 1.5]),
    picks=st.tuples(st.floats(0, 1, exclude_max=True), st.floats(0, 1, exclude_max=True)),
)
def test_astar_properties(occ, clearance, picks):
    grid = GridMap(occ)
    blocked = inflate(grid, clearance)
    free = np.argwhere(~blocked)
    if len(free) == 0:
        return
    s, g = (free[int(p * len(free))] for p in picks)
    expected = dijkstra_length(blocked, s, g)
    start, goal = grid.cell_centre(*s), grid.cell_centre(*g)
    if np.isinf(expected):
        with pytest.raises(NoPathError):
            astar(grid, start, goal, clearance)
        return
    path = astar(grid, start, goal, clearance)
    check_grid_path(path, blocked, s, g)
    assert path.length == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_astar_crosses_a_cluttered_200x200_map():
    # Its speed is benchmarks/planning.py's to measure; a test only checks the answer.
    occ = rect_map(11, 200, 200, 0.2, keep_free=[(0, 8, 0, 8), (192, 200, 192, 200)])
    grid = GridMap(occ)
    path = astar(grid, (2.5, 2.5), (197.5, 197.5), 1.5)
    check_grid_path(path, inflate(grid, 1.5), (2, 2), (197, 197))


# -- errors ----------------------------------------------------------------------------------
def _error_grid() -> GridMap:
    occ = np.zeros((10, 10), bool)
    occ[4:6, 4:6] = True
    occ[:, 8] = True  # wall: column 9 is cut off
    return GridMap(occ, resolution=1.0, origin=(0.0, 0.0))


@pytest.mark.parametrize("which", ["start", "goal"])
@pytest.mark.parametrize(
    ("point", "clearance", "cell", "words"),
    [
        ((-0.5, 3.2), 0.0, "(row 3, col -1)", "outside the map"),
        ((3.0, 10.0), 0.0, "(row 10, col 3)", "outside the map"),
        ((4.5, 5.2), 0.0, "(row 5, col 4)", "inside an obstacle"),
        ((3.5, 4.5), 1.5, "(row 4, col 3)", "inflated"),
    ],
)
def test_bad_start_or_goal_names_which_point_and_cell(which, point, clearance, cell, words):
    grid = _error_grid()
    other = (1.5, 1.5)
    args = (point, other) if which == "start" else (other, point)
    with pytest.raises(ValueError) as info:
        astar(grid, *args, clearance=clearance)
    message = str(info.value)
    assert not isinstance(info.value, NoPathError)
    assert message.startswith(which)
    assert f"({point[0]:g}, {point[1]:g})" in message
    assert cell in message and words in message
    with pytest.raises(ValueError, match=re.escape(cell)):
        plan_reference(grid, *args, clearance=clearance)


def test_no_path_error_names_start_and_goal():
    grid = _error_grid()
    with pytest.raises(NoPathError) as info:
        plan_path(grid, (1.5, 1.5), (9.5, 2.5))
    message = str(info.value)
    assert isinstance(info.value, ValueError)
    assert "start (1.5, 1.5)" in message and "goal (9.5, 2.5)" in message
    assert "(1, 1)" in message and "(2, 9)" in message


def test_non_finite_points_and_bad_clearance_are_rejected():
    grid = _error_grid()
    with pytest.raises(ValueError, match="start"):
        astar(grid, (np.nan, 1.0), (1.5, 1.5))
    with pytest.raises(ValueError, match="goal"):
        astar(grid, (1.5, 1.5), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="clearance"):
        astar(grid, (1.5, 1.5), (2.5, 2.5), clearance=np.inf)
    with pytest.raises(ValueError, match="coincide"):
        plan_reference(grid, (1.5, 1.5), (1.5, 1.5))


# -- CHOMP -----------------------------------------------------------------------------------
def test_signed_field_and_gradient():
    occ = rect_map(5, 15, 18, 0.25)
    field = _signed_field(occ)
    free = ~occ
    np.testing.assert_allclose(field[free], distance_transform_edt(free)[free])
    assert np.all(field[occ] <= -1.0)
    rng = np.random.default_rng(0)
    z = rng.uniform([1.0, 1.0], [17.0, 14.0], (50, 2))
    _, grad = _bilinear(field, z)
    h = 1e-6
    for k in range(2):
        dz = np.zeros(2)
        dz[k] = h
        fd = (_bilinear(field, z + dz)[0] - _bilinear(field, z - dz)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, k], fd, atol=1e-5)


def test_chomp_gradient_matches_finite_differences():
    occ = rect_map(7, 20, 20, 0.2, keep_free=[(0, 3, 0, 20)])
    field = _signed_field(occ)
    rng = np.random.default_rng(2)
    free = np.column_stack((np.linspace(2, 18, 30), 1.5 + 0.3 * rng.standard_normal(30)))
    ends = np.array([[1.0, 1.5], [19.0, 1.5]])
    weights = rng.uniform(1.0, 10.0, 30)
    problem = _Problem(field, ends, 0.6, 2.5, ChompConfig(), weights)
    _, grad, curv = problem.cost_grad(free)
    assert curv.shape == (30,) and np.all(curv >= 0)
    fd = np.zeros_like(free)
    h = 1e-6
    for i in range(30):
        for k in range(2):
            step = np.zeros_like(free)
            step[i, k] = h
            fd[i, k] = (
                problem.cost_grad(free + step, False)[0] - problem.cost_grad(free - step, False)[0]
            ) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("clearance", [0.0, 1.0, 1.5, 2.0])
def test_chomp_keeps_clearance_and_smooths(cluttered, clearance):
    start, goal = (1.5, 1.5), (58.5, 58.5)
    planned = plan_path(cluttered, start, goal, clearance)
    smooth = planned.smooth
    assert isinstance(planned, PlannedPath)
    np.testing.assert_array_equal(smooth[0], start)
    np.testing.assert_array_equal(smooth[-1], goal)
    raw = resample_count(raw_polyline(planned.astar, start, goal), len(smooth))
    # The guarantee: wherever the A* path keeps the clearance, so does the smooth one.
    raw_d = centre_distance(cluttered, raw)
    smooth_d = centre_distance(cluttered, smooth)
    required = np.minimum(clearance, raw_d)
    assert np.all(smooth_d >= required - 1e-9)
    if clearance >= 1.5:  # the A* path keeps these everywhere (cell centres off the lattice)
        assert raw_d.min() >= clearance - 1e-9 and smooth_d.min() >= clearance - 1e-9
    assert not cluttered.is_occupied(smooth).any() and cluttered.contains(smooth).all()
    # The distance transform at the cells the smooth path visits agrees: none is occupied.
    edt = distance_transform_edt(~cluttered.occupancy)
    rows, cols = cluttered.world_to_cell(smooth)
    assert np.all(edt[rows, cols] > 0)
    assert sum_sq_second_diff(smooth) < 0.5 * sum_sq_second_diff(raw)
    assert planned.length <= planned.astar.length + 1e-9
    spacing = np.hypot(*np.diff(smooth, axis=0).T)
    assert spacing.max() <= 0.5 + 1e-9 and spacing.min() > 0.2


def test_chomp_repairs_a_path_that_the_optimiser_would_ruin(cluttered):
    # Without the obstacle term CHOMP pulls the path straight through obstacles; the repair
    # stage must still deliver the guarantee.
    start, goal = (1.5, 1.5), (58.5, 58.5)
    path = astar(cluttered, start, goal, 1.5)
    raw_line = raw_polyline(path, start, goal)
    config = ChompConfig(obstacle_weight=0.0)
    smooth = chomp(cluttered, raw_line, 1.5, config)
    raw = resample_count(raw_line, len(smooth))
    required = np.minimum(1.5, centre_distance(cluttered, raw))
    assert np.all(centre_distance(cluttered, smooth) >= required - 1e-9)
    assert not cluttered.is_occupied(smooth).any()


@pytest.mark.parametrize("seed", range(6))
def test_chomp_guarantee_on_random_maps(seed):
    rng = np.random.default_rng(100 + seed)
    occ = rect_map(seed, 40, 50, 0.2)
    resolution = float(rng.choice([1.0, 0.5]))
    grid = GridMap(occ, resolution, origin=(-3.0, 7.0))
    clearance = float(rng.choice([0.0, 1.0, 1.5, 2.5])) * resolution
    free = np.argwhere(~inflate(grid, clearance))
    for _ in range(3):
        s, g = free[rng.choice(len(free), 2, replace=False)]
        start = grid.cell_centre(*s) + rng.uniform(-0.45, 0.45, 2) * resolution
        goal = grid.cell_centre(*g) + rng.uniform(-0.45, 0.45, 2) * resolution
        try:
            planned = plan_path(grid, start, goal, clearance)
        except NoPathError:
            continue
        smooth = planned.smooth
        raw = resample_count(raw_polyline(planned.astar, start, goal), len(smooth))
        required = np.minimum(clearance, centre_distance(grid, raw))
        assert np.all(centre_distance(grid, smooth) >= required - 1e-9)
        assert not grid.is_occupied(smooth).any() and grid.contains(smooth).all()
        np.testing.assert_allclose(obstacle_distance(grid, smooth), centre_distance(grid, smooth))


def test_chomp_on_open_map_gives_the_straight_line():
    grid = GridMap(np.zeros((20, 30), bool))
    planned = plan_path(grid, (1.5, 2.5), (27.5, 17.5))
    chord = np.array([26.0, 15.0]) / np.hypot(26.0, 15.0)
    offsets = planned.smooth - planned.smooth[0]
    np.testing.assert_allclose(offsets[:, 0] * chord[1] - offsets[:, 1] * chord[0], 0, atol=1e-6)


def test_chomp_curvature_is_bounded(cluttered):
    planned = plan_path(cluttered, (1.5, 1.5), (58.5, 58.5), 1.5)
    assert turning_curvature(planned.smooth).max() < 1.0
    raw = resample_count(raw_polyline(planned.astar, (1.5, 1.5), (58.5, 58.5)), 200)
    assert turning_curvature(raw).max() > 1.0  # the A* staircase has kinks


def test_chomp_input_validation(cluttered):
    with pytest.raises(ValueError, match="path_points"):
        chomp(cluttered, np.zeros((3, 3)), 1.0)
    with pytest.raises(ValueError, match="NaN"):
        chomp(cluttered, np.array([[1.0, 1.0], [np.nan, 2.0]]), 1.0)
    with pytest.raises(ValueError, match="obstacle_weight"):
        ChompConfig(obstacle_weight=-1.0)
    with pytest.raises(ValueError, match="max_iterations"):
        ChompConfig(max_iterations=1.5)
    with pytest.raises(TypeError):
        ChompConfig(unknown=1.0)  # type: ignore[call-arg]
    single = chomp(cluttered, np.array([[1.5, 1.5], [1.5, 1.5]]), 0.0)
    assert single.shape == (1, 2)


def test_classic_chomp_metric_also_keeps_the_guarantee(cluttered):
    config = ChompConfig(obstacle_metric=False, max_iterations=100)
    planned = plan_path(cluttered, (1.5, 1.5), (58.5, 58.5), 1.5, config)
    assert centre_distance(cluttered, planned.smooth).min() >= 1.5 - 1e-9


# -- reference trajectory ------------------------------------------------------------------------
def test_reference_respects_yaw_rate_and_follower_speed(cluttered):
    max_speed, max_yaw_rate = 1.0, np.pi / 4
    planned, reference = plan_reference(
        cluttered,
        (1.5, 1.5),
        (58.5, 58.5),
        clearance=1.5,
        nominal_speed=0.5,
        follower_offsets=V_OFFSETS,
        max_speed=max_speed,
        max_yaw_rate=max_yaw_rate,
    )
    np.testing.assert_array_equal(reference.poses[:, :2], planned.smooth)
    dt = 0.002
    t = np.arange(0.0, reference.duration, dt)
    pose = reference.sample(t)
    # Finite differences of the sampled reference, not the planner's own speed numbers.
    yaw_rate = np.diff(pose[:, 2]) / dt
    assert np.max(np.abs(yaw_rate)) <= max_yaw_rate * (1 + 1e-3)
    leader_speed = np.hypot(*np.diff(pose[:, :2], axis=0).T) / dt
    assert leader_speed.max() <= max_speed * (1 + 1e-3)
    cos, sin = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    for ox, oy in V_OFFSETS:
        follower = pose[:, :2] + np.column_stack((cos * ox - sin * oy, sin * ox + cos * oy))
        speed = np.hypot(*np.diff(follower, axis=0).T) / dt
        assert speed.max() <= max_speed * (1 + 1e-2)
    assert reference.duration > planned.length / 0.5


def test_reference_respects_a_binding_yaw_rate_limit(cluttered):
    max_yaw_rate = 0.05
    _, reference = plan_reference(
        cluttered, (1.5, 1.5), (58.5, 58.5), 1.0, nominal_speed=1.0, max_yaw_rate=max_yaw_rate
    )
    dt = 0.002
    pose = reference.sample(np.arange(0.0, reference.duration, dt))
    yaw_rate = np.abs(np.diff(pose[:, 2]) / dt)
    assert yaw_rate.max() <= max_yaw_rate * (1 + 1e-3)
    assert yaw_rate.max() > 0.5 * max_yaw_rate  # the limit really is what slows the leader


def test_single_row_map_and_map_without_obstacles():
    row = GridMap(np.zeros((1, 12), bool))
    planned = plan_path(row, (0.5, 0.5), (11.5, 0.5), 0.0)
    np.testing.assert_allclose(planned.smooth[:, 1], 0.5)
    assert planned.length == pytest.approx(11.0)
    assert np.all(np.isinf(obstacle_distance(row, planned.smooth)))


def test_plan_reference_passes_limits():
    grid = GridMap(np.zeros((10, 40), bool))
    _, slow = plan_reference(grid, (1.5, 5.5), (38.5, 5.5), nominal_speed=0.2, max_accel=0.1)
    assert slow.speed.max() == pytest.approx(0.2)
    with pytest.raises(TypeError):
        plan_reference(grid, (1.5, 5.5), (38.5, 5.5), not_a_limit=1.0)


# -- determinism -----------------------------------------------------------------------------------
def test_planning_is_deterministic(cluttered):
    first = plan_path(cluttered, (1.5, 1.5), (58.5, 58.5), 1.5)
    again = plan_path(GridMap(cluttered.occupancy.copy()), (1.5, 1.5), (58.5, 58.5), 1.5)
    np.testing.assert_array_equal(first.astar.cells, again.astar.cells)
    np.testing.assert_array_equal(first.smooth, again.smooth)
    assert first.astar.length == again.astar.length
