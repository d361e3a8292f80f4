"""Big maps (issue 15, item 4): what holds at real warehouse sizes, results only.

How fast the 1674 x 1006 warehouse loads, plans, resets and steps is measured by
``benchmarks/planning.py``; here: the obstacle index costs a fraction of a byte per cell, not
memory per occupied cell; queries stay exact where a scan crosses many blocks and rings (fine
cells, far obstacles, points off the map); a big map reads back identically from ``.npy`` and
from a ROS YAML + PGM pair; a World builds its obstacle boxes once per map.
"""

import tracemalloc

import numpy as np
import pytest
from PIL import Image

from vform_env.gridmap import GridMap
from vform_env.world import World


def brute_nearest(grid: GridMap, point, k: int, radius: float) -> np.ndarray:
    """The k nearest occupied centres within ``radius``, by d2 then row-major index."""
    centres = grid.cell_centre(*np.nonzero(grid.occupancy))
    d2 = (centres[:, 0] - point[0]) ** 2 + (centres[:, 1] - point[1]) ** 2
    keep = np.flatnonzero(d2 <= radius**2) if np.isfinite(radius) else np.arange(len(d2))
    return centres[keep[np.lexsort((keep, d2[keep]))][:k]]


def brute_clearance(grid: GridMap, point, radius: float) -> float:
    centres = grid.cell_centre(*np.nonzero(grid.occupancy))
    delta = np.abs(centres - point) - 0.5 * grid.resolution
    outside = np.hypot(*np.maximum(delta, 0.0).T)
    return float(np.min(outside + np.minimum(delta.max(axis=1), 0.0)) - radius)


def warehouse_like(rows: int, cols: int, seed: int) -> np.ndarray:
    """Walls, rack-like blocks and ragged, speckled edges, ~15 % occupied."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((rows, cols), dtype=bool)
    occ[:8], occ[-8:], occ[:, :8], occ[:, -8:] = True, True, True, True
    for c in range(60, cols - 120, 170):
        for r0, r1 in ((40, rows // 2 - 130), (rows // 2 + 130, rows - 40)):
            occ[r0:r1, c : c + 70] = rng.random() < 0.8
    edge = (occ ^ np.roll(occ, 1, axis=0)) | (occ ^ np.roll(occ, 1, axis=1))
    occ ^= edge & (rng.random(occ.shape) < 0.3)
    occ |= rng.random(occ.shape) < 0.001
    return occ


def test_the_obstacle_index_costs_a_quarter_byte_per_cell_not_memory_per_obstacle():
    occupancy = np.random.default_rng(0).random((2000, 2000)) < 0.2  # 800,000 occupied cells
    tracemalloc.start()
    try:
        grid = GridMap(occupancy)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert grid.index_nbytes <= 0.26 * occupancy.size
    # The map's own copy, the index and its temporaries (~1.5x the grid's bytes): a KD-tree's
    # (M, 2) float centres alone were 3.2x the grid's bytes here.
    assert peak < 2 * occupancy.nbytes
    assert grid.clearance(np.array([[1000.2, 999.7]])).shape == (1,)


@pytest.mark.parametrize("density", [0.0001, 0.15])
def test_queries_on_a_fine_big_map_are_exact(density):
    # 0.03 m per cell: the 6 m filter radius spans 200 cells, so a query walks up to 25 rings
    # of blocks (sparse map: most of them empty, then one far obstacle).
    rng = np.random.default_rng(4)
    occupancy = (
        warehouse_like(900, 1500, 1) if density > 0.01 else rng.random((900, 1500)) < density
    )
    grid = GridMap(occupancy, 0.03, (-5.0, 2.0))
    xmin, xmax, ymin, ymax = grid.extent
    points = np.vstack(
        (
            rng.uniform([xmin, ymin], [xmax, ymax], size=(12, 2)),
            [[xmin - 7.0, ymin - 3.0], [xmax + 40.0, (ymin + ymax) / 2]],  # off the map
        )
    )
    for radius in (6.0, np.inf):
        centres, mask = grid.nearest_cells(points, 60, radius)
        for point, got, valid in zip(points, centres, mask, strict=True):
            expected = brute_nearest(grid, point, 60, radius)
            assert valid.sum() == len(expected)
            np.testing.assert_array_equal(got[: len(expected)], expected)
    clearance = grid.clearance(points, 0.3)
    assert clearance.tolist() == [brute_clearance(grid, p, 0.3) for p in points]


def test_a_big_map_reads_back_the_same_from_npy_and_from_ros_yaml_and_pgm(tmp_path):
    occupancy = warehouse_like(1006, 1674, 2)
    np.save(tmp_path / "depot.npy", occupancy)
    # map_server pictures: top row first, occupied black, free near-white.
    picture = np.where(np.flipud(occupancy), 0, 254).astype(np.uint8)
    Image.fromarray(picture).save(tmp_path / "depot.pgm")
    (tmp_path / "depot.yaml").write_text(
        "image: depot.pgm\nresolution: 0.03\norigin: [-1.5, 2.25, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    from_npy = GridMap.load(tmp_path / "depot.npy", 0.03, (-1.5, 2.25))
    from_ros = GridMap.load(tmp_path / "depot.yaml")
    assert from_npy == from_ros == GridMap(occupancy, 0.03, (-1.5, 2.25))
    points = np.array([[10.0, 12.0], [30.0, 1.0]])
    for got, expected in zip(
        from_npy.nearest_cells(points, 8), from_ros.nearest_cells(points, 8), strict=True
    ):
        np.testing.assert_array_equal(got, expected)


def test_a_world_covers_a_big_map_with_boxes_built_once_per_map():
    grid = GridMap(warehouse_like(400, 700, 3), 0.03)
    poses = np.array([[10.5, 6.0, 0.0]])
    first, second = World(grid, poses, 0.3, 0.1, 4), World(grid, poses, 0.3, 0.1, 4)
    assert first._boxes is second._boxes  # kept with the map, not rebuilt per reset
    covered = np.zeros(grid.shape, dtype=int)
    for (x0, y0), _, (x1, y1), _ in first._boxes:
        c0, r0 = round(x0 / 0.03), round(y0 / 0.03)
        c1, r1 = round(x1 / 0.03), round(y1 / 0.03)
        covered[r0:r1, c0:c1] += 1
    assert np.array_equal(covered, grid.occupancy.astype(int))
    # One rebuild of the space per box at most (see vform_env.world), never more often than
    # every 1024 steps.
    assert first.num_obstacle_shapes > 1024
    assert first.rebase_after == first.num_obstacle_shapes
