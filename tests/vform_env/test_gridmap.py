import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from vform_env.gridmap import GridMap, MapFormatError


def test_cell_convention_round_trip():
    grid = GridMap(np.zeros((4, 6), dtype=bool), resolution=0.5, origin=(-1.0, 2.0))
    assert np.allclose(grid.cell_centre(0, 0), [-0.75, 2.25])
    assert np.allclose(grid.cell_centre(3, 5), [-1.0 + 5.5 * 0.5, 2.0 + 3.5 * 0.5])
    rows, cols = grid.world_to_cell(grid.cell_centre(np.array([1, 3]), np.array([4, 0])))
    assert rows.tolist() == [1, 3] and cols.tolist() == [4, 0]
    assert grid.extent == (-1.0, 2.0, 2.0, 4.0)
    assert grid.contains(np.array([[-0.9, 2.1], [2.1, 3.0]])).tolist() == [True, False]


def test_row_is_y_and_col_is_x():
    occupancy = np.zeros((5, 8), dtype=bool)
    occupancy[1, 6] = True
    grid = GridMap(occupancy)
    assert np.allclose(grid.occupied_centres, [[6.5, 1.5]])
    assert grid.is_occupied(np.array([[6.2, 1.9], [1.5, 6.5]])).tolist() == [True, False]


def test_invalid_grids_raise():
    with pytest.raises(ValueError, match="2-D"):
        GridMap(np.zeros(5, dtype=bool))
    with pytest.raises(ValueError, match="0 and 1"):
        GridMap(np.full((2, 2), 3))
    with pytest.raises(ValueError, match="resolution"):
        GridMap(np.zeros((2, 2), dtype=bool), resolution=0.0)


# -- obstacle queries against brute force ----------------------------------------------------
# The references score every occupied cell with the arithmetic the queries promise
# (d2 = dx**2 + dy**2 of the cell centres; the cell square's signed distance) and rank ties by
# row-major index, so the queries must agree with them exactly, not approximately.
def brute_nearest(grid: GridMap, point, k: int, radius: float) -> np.ndarray:
    """The k nearest occupied centres to ``point`` within ``radius``, ties in row-major order."""
    centres = grid.cell_centre(*np.nonzero(grid.occupancy))
    d2 = (centres[:, 0] - point[0]) ** 2 + (centres[:, 1] - point[1]) ** 2
    keep = np.flatnonzero(d2 <= radius**2) if np.isfinite(radius) else np.arange(len(d2))
    order = keep[np.lexsort((keep, d2[keep]))]  # by d2, then by row-major index
    return centres[order[:k]]


def brute_clearance(grid: GridMap, points: np.ndarray, radius: float) -> np.ndarray:
    centres = grid.cell_centre(*np.nonzero(grid.occupancy))
    if not len(centres):
        return np.full(len(points), np.inf)
    delta = np.abs(centres[None] - points[:, None]) - 0.5 * grid.resolution
    outside = np.hypot(*np.maximum(delta, 0.0).transpose(2, 0, 1))
    inside = np.minimum(np.max(delta, axis=-1), 0.0)
    return np.min(outside + inside, axis=1) - radius


@st.composite
def maps_and_points(draw):
    """A random small map (possibly empty or full), and points on it, at its cells' centres
    and corners (where ties are) and off it."""
    rows, cols = draw(st.integers(1, 40)), draw(st.integers(1, 40))
    density = draw(st.sampled_from([0.0, 0.01, 0.1, 0.3, 0.9, 1.0]))
    resolution = draw(st.sampled_from([0.03, 0.5, 1.0, 2.0]))
    origin = draw(st.tuples(*[st.sampled_from([0.0, -3.3, 7.25, 1e3])] * 2))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    grid = GridMap(rng.random((rows, cols)) < density, resolution, origin)
    xmin, xmax, ymin, ymax = grid.extent
    span = max(xmax - xmin, ymax - ymin)
    cells = rng.integers(0, (rows, cols), size=(8, 2))
    centres = grid.cell_centre(cells[:, 0], cells[:, 1])
    points = np.vstack(
        (
            rng.uniform([xmin, ymin], [xmax, ymax], size=(6, 2)),
            rng.uniform(
                [xmin - 3 * span, ymin - 3 * span], [xmax + 3 * span, ymax + 3 * span], size=(4, 2)
            ),
            centres,
            centres + 0.5 * resolution,  # cell corners
            [[xmin - 1e4 * span, ymax + 1e4 * span]],  # far off the map
        )
    )
    return grid, points


@settings(max_examples=150, deadline=None)
@given(
    case=maps_and_points(),
    k=st.integers(1, 70),
    radius=st.one_of(st.floats(0.0, 12.0), st.integers(0, 8).map(float), st.just(np.inf)),
)
def test_nearest_cells_are_exactly_the_brute_force_ones(case, k, radius):
    grid, points = case
    radius *= grid.resolution  # whole numbers of cells put cells exactly on the radius
    centres, mask = grid.nearest_cells(points, k, radius)
    assert centres.shape == (len(points), k, 2) and mask.shape == (len(points), k)
    for point, got, valid in zip(points, centres, mask, strict=True):
        expected = brute_nearest(grid, point, k, radius)
        n = len(expected)
        assert valid.tolist() == [True] * n + [False] * (k - n)
        np.testing.assert_array_equal(got[:n], expected)  # same cells, same order, same bits
        assert np.isnan(got[n:]).all()


@settings(max_examples=60, deadline=None)
@given(case=maps_and_points(), k=st.integers(1, 12), radius=st.floats(0.0, 6.0))
def test_nearest_cells_into_fills_only_what_it_found(case, k, radius):
    grid, points = case
    radius *= grid.resolution
    centres = np.full((len(points), k, 2), -7.0)
    counts = np.full(len(points), -1, dtype=np.int64)
    grid.nearest_cells_into(points, radius, centres, counts)
    for point, got, n in zip(points, centres, counts, strict=True):
        expected = brute_nearest(grid, point, k, radius)
        assert n == len(expected)
        np.testing.assert_array_equal(got[:n], expected)
        assert (got[n:] == -7.0).all()  # the padding is left as it was


@settings(max_examples=100, deadline=None)
@given(case=maps_and_points(), radius=st.sampled_from([0.0, 0.3, 2.0]))
def test_clearance_is_the_brute_force_minimum_over_every_cell(case, radius):
    grid, points = case
    np.testing.assert_array_equal(
        grid.clearance(points, radius), brute_clearance(grid, points, radius)
    )
    # Any leading shape: (..., 2) points give (...) clearances.
    assert grid.clearance(points.reshape(-1, 1, 2), radius).shape == (len(points), 1)


@settings(max_examples=60, deadline=None)
@given(case=maps_and_points(), radius=st.integers(0, 6).map(float))
def test_cells_within_are_all_cells_in_the_disc_nearest_first(case, radius):
    grid, points = case
    radius *= grid.resolution
    centres = grid.cell_centre(*np.nonzero(grid.occupancy))
    for point in points:
        inside = centres[
            (centres[:, 0] - point[0]) ** 2 + (centres[:, 1] - point[1]) ** 2 <= radius**2
        ]
        expected = inside[np.argsort(np.hypot(*(inside - point).T), kind="stable")]
        np.testing.assert_array_equal(grid.cells_within(point, radius), expected.reshape(-1, 2))


def test_queries_on_a_map_without_obstacles():
    grid = GridMap(np.zeros((30, 20), dtype=bool), 0.5, (-2.0, 1.0))
    points = np.array([[0.0, 3.0], [-100.0, 50.0]])
    centres, mask = grid.nearest_cells(points, 4)
    assert not mask.any() and np.isnan(centres).all()
    counts = np.full(2, 9, dtype=np.int64)
    grid.nearest_cells_into(points, 3.0, np.zeros((2, 4, 2)), counts)
    assert counts.tolist() == [0, 0]
    assert np.isinf(grid.clearance(points)).all()
    assert grid.cells_within(points[0], 5.0).shape == (0, 2)


def test_cells_within_and_unbounded_nearest():
    occupancy = np.zeros((10, 10), dtype=bool)
    occupancy[[1, 5, 8], [1, 5, 2]] = True
    grid = GridMap(occupancy)
    within = grid.cells_within(np.array([5.0, 5.0]), 2.0)
    assert np.allclose(within, [[5.5, 5.5]])
    centres, mask = grid.nearest_cells(np.array([[0.0, 0.0]]), 5)
    assert mask.sum() == 3 and np.allclose(centres[0, 0], [1.5, 1.5])


def test_clearance_to_cell_squares():
    occupancy = np.zeros((6, 6), dtype=bool)
    occupancy[2, 3] = True  # square x in [3, 4], y in [2, 3]
    grid = GridMap(occupancy)
    points = np.array([[3.5, 0.5], [5.0, 4.0], [3.5, 2.5], [3.5, 3.2]])
    expected = np.array([1.5, np.sqrt(2.0), -0.5, 0.2]) - 0.3
    assert np.allclose(grid.clearance(points, radius=0.3), expected)
    assert np.isinf(GridMap(np.zeros((3, 3), dtype=bool)).clearance(np.zeros((1, 2)))).all()


def test_load_npy_png_and_ros(tmp_path):
    occupancy = np.zeros((4, 5), dtype=bool)
    occupancy[0, 1] = occupancy[3, 4] = True
    np.save(tmp_path / "map.npy", occupancy)
    assert np.array_equal(GridMap.load(tmp_path / "map.npy").occupancy, occupancy)
    # Pictures are stored top row first: flip so that row 0 is the bottom.
    picture = np.where(np.flipud(occupancy), 0, 255).astype(np.uint8)
    Image.fromarray(picture).save(tmp_path / "map.png")
    assert np.array_equal(GridMap.load(tmp_path / "map.png").occupancy, occupancy)
    Image.fromarray(picture).save(tmp_path / "map.pgm")
    (tmp_path / "map.yaml").write_text(
        "image: map.pgm\nresolution: 0.05\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    ros = GridMap.load(tmp_path / "map.yaml")
    assert np.array_equal(ros.occupancy, occupancy)
    assert ros.resolution == 0.05 and ros.origin == (-1.0, 2.0)


def test_bad_map_files_say_what_is_wrong(tmp_path):
    with pytest.raises(MapFormatError, match="not found"):
        GridMap.load(tmp_path / "missing.npy")
    (tmp_path / "junk.png").write_bytes(b"not a picture")
    with pytest.raises(MapFormatError, match="not a readable image"):
        GridMap.load(tmp_path / "junk.png")
    np.save(tmp_path / "flat.npy", np.zeros(4))
    with pytest.raises(MapFormatError, match="2-D"):
        GridMap.load(tmp_path / "flat.npy")
    (tmp_path / "bad.yaml").write_text("image: nothere.pgm\nresolution: 1\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="image file not found"):
        GridMap.load(tmp_path / "bad.yaml")
    (tmp_path / "short.yaml").write_text("resolution: 1\n")
    with pytest.raises(MapFormatError, match="missing field 'image'"):
        GridMap.load(tmp_path / "short.yaml")
    with pytest.raises(MapFormatError, match="unknown map format"):
        GridMap.load(tmp_path / "map.txt")


def test_pickle_round_trip_rebuilds_queries():
    import pickle

    grid = GridMap(np.eye(5, dtype=bool), 0.5)
    copy = pickle.loads(pickle.dumps(grid))
    assert copy == grid
    assert np.allclose(
        copy.clearance(np.array([[0.0, 2.0]])), grid.clearance(np.array([[0.0, 2.0]]))
    )
