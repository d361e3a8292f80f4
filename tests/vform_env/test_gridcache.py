"""NearbyCells answers every query exactly as the ring scan does, whatever the points do."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import vform_env
from vform_env.gridcache import MAX_BYTES, NearbyCells
from vform_env.gridmap import GridMap


def brute_nearest(grid: GridMap, point, k: int, radius: float) -> np.ndarray:
    """The k nearest occupied centres within ``radius``, ties in row-major order."""
    centres = grid.cell_centre(*np.nonzero(grid.occupancy))
    d2 = (centres[:, 0] - point[0]) ** 2 + (centres[:, 1] - point[1]) ** 2
    keep = np.flatnonzero(d2 <= radius**2)
    return centres[keep[np.lexsort((keep, d2[keep]))][:k]]


@st.composite
def walks(draw):
    """A random map and P points walking on it: creeping (within the anchor margin), striding
    (past it), jumping anywhere, off the map, or not a number."""
    rows, cols = draw(st.integers(1, 60)), draw(st.integers(1, 60))
    density = draw(st.sampled_from([0.0, 0.02, 0.1, 0.4, 1.0]))
    resolution = draw(st.sampled_from([0.03, 0.5, 1.0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    grid = GridMap(rng.random((rows, cols)) < density, resolution, (1.5, -2.0))
    radius = draw(st.sampled_from([0.7, 3.0, 8.0])) * resolution
    xmin, xmax, ymin, ymax = grid.extent
    p, steps = draw(st.integers(1, 4)), 40
    points = np.empty((steps, p, 2))
    points[0] = rng.uniform([xmin, ymin], [xmax, ymax], (p, 2))
    for t in range(1, steps):
        kind = rng.choice(["creep", "stride", "jump", "away", "nan"], p=[0.6, 0.2, 0.1, 0.05, 0.05])
        size = {"creep": 0.02, "stride": 0.3, "jump": 0.0, "away": 0.0, "nan": 0.0}[kind]
        points[t] = points[t - 1] + rng.normal(0.0, size * radius, (p, 2))
        if kind == "jump":
            points[t] = rng.uniform([xmin, ymin], [xmax, ymax], (p, 2))
        elif kind == "away":
            points[t] = [xmax + 50 * radius, ymin]
        elif kind == "nan":
            points[t, 0] = np.nan
        if not np.isfinite(points[t - 1]).all():
            points[t] = rng.uniform([xmin, ymin], [xmax, ymax], (p, 2))
    return grid, radius, points


@settings(max_examples=80, deadline=None)
@given(case=walks(), k=st.integers(1, 40), capacity=st.sampled_from([1, 2, 8, 41, 256]))
def test_every_answer_is_the_ring_scans(case, k, capacity):
    grid, radius, points = case
    nearby = NearbyCells(grid, points.shape[1], radius, capacity)
    for t, at in enumerate(points):
        if t == 25:
            nearby.reset()  # as after an env reset: answers do not change
        got = np.full((len(at), k, 2), -7.0)
        got_n = np.full(len(at), -1, dtype=np.int64)
        nearby.query(at, got, got_n)
        want = np.full((len(at), k, 2), -7.0)
        want_n = np.full(len(at), -1, dtype=np.int64)
        grid.nearest_cells_into(at, radius, want, want_n)
        np.testing.assert_array_equal(got_n, want_n)
        np.testing.assert_array_equal(got, want)  # same cells, order, bits; padding untouched


def test_a_crowded_walk_matches_brute_force():
    """Points creeping over a dense map, more cells near each than their lists hold (full
    lists, vouched for by their last cell), checked against every cell."""
    rng = np.random.default_rng(3)
    grid = GridMap(rng.random((50, 50)) < 0.5, 0.1)
    nearby = NearbyCells(grid, 2, 0.8, capacity=64)
    full = 0
    at = np.array([[2.0, 2.0], [3.1, 1.7]])
    for _ in range(60):
        at = at + rng.normal(0.0, 0.02, at.shape)
        centres, counts = np.zeros((2, 30, 2)), np.zeros(2, dtype=np.int64)
        nearby.query(at, centres, counts)
        full += int((nearby._state[:, 3] >= 0).sum())  # lists that hold 64 of more cells
        for point, got, n in zip(at, centres, counts, strict=True):
            want = brute_nearest(grid, point, 30, 0.8)
            assert n == len(want) == 30
            np.testing.assert_array_equal(got[:n], want)
    assert full == 120


def test_the_radius_must_be_finite_and_positive_and_the_points_as_many_as_built_for():
    grid = GridMap(np.zeros((4, 4), bool))
    for radius in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="radius"):
            NearbyCells(grid, 3, radius)
    nearby = NearbyCells(grid, 2, 1.0)
    assert nearby.capacity == 256
    with pytest.raises(ValueError, match="2 points, got 6"):
        nearby.query(np.zeros((6, 2)), np.zeros((6, 4, 2)), np.zeros(6, dtype=np.int64))


def test_many_points_get_shorter_lists_and_the_same_answers():
    """300,000 points: the lists stay within MAX_BYTES, too short to answer k = 8, so every
    query scans the rings (the same answers, as ever)."""
    rng = np.random.default_rng(5)
    grid = GridMap(rng.random((40, 40)) < 0.2, 0.5)
    nearby = NearbyCells(grid, 300_000, 3.0)
    assert nearby.capacity * 32 * 300_000 <= MAX_BYTES and nearby.capacity < 8
    points = rng.uniform(0.0, 20.0, (300_000, 2))
    got, got_n = np.zeros((300_000, 8, 2)), np.zeros(300_000, dtype=np.int64)
    nearby.query(points, got, got_n)
    want, want_n = np.zeros_like(got), np.zeros_like(got_n)
    grid.nearest_cells_into(points, 3.0, want, want_n)
    np.testing.assert_array_equal(got_n, want_n)
    np.testing.assert_array_equal(got, want)


def test_env_infos_are_those_of_a_fresh_scan_every_step():
    """The env's obstacles come through its caches; each step they equal a fresh query of the
    measured positions (noise on: the points jitter), across a reset."""
    env = vform_env.parallel_env("warehouse")
    env.reset(seed=4)
    seen = 0
    rng = np.random.default_rng(0)
    radius, k = env.config.obstacle_filter_radius, env.config.max_obstacles
    for step in range(120):
        if step == 60:
            env.reset(seed=5)
        high = env.action_space("robot_0").high
        _, _, _, _, infos = env.step({a: rng.uniform(-high, high) for a in env.agents})
        centres = np.zeros((env.num_agents, k, 2))
        counts = np.zeros(env.num_agents, dtype=np.int64)
        env.grid.nearest_cells_into(env.measured_poses[:, :2], radius, centres, counts)
        seen += counts.sum()
        for i, agent in enumerate(env.possible_agents):
            mask = infos[agent]["obstacle_mask"]
            assert mask.sum() == counts[i]
            np.testing.assert_array_equal(infos[agent]["obstacles"][mask], centres[i, : counts[i]])
    assert seen > 0  # the robots did see cells
