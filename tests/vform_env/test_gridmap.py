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


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    resolution=st.sampled_from([0.5, 1.0, 2.0]),
    k=st.integers(1, 70),
    radius=st.floats(0.5, 9.0),
)
def test_nearest_cells_match_brute_force(seed, resolution, k, radius):
    rng = np.random.default_rng(seed)
    grid = GridMap(rng.random((30, 40)) < 0.25, resolution, (1.0, -2.0))
    xmin, xmax, ymin, ymax = grid.extent
    points = rng.uniform([xmin - 2, ymin - 2], [xmax + 2, ymax + 2], size=(6, 2))
    centres, mask = grid.nearest_cells(points, k, radius)
    for point, got, valid in zip(points, centres, mask, strict=True):
        distance = np.hypot(*(grid.occupied_centres - point).T)
        expected = np.sort(distance[distance <= radius])[:k]
        found = np.hypot(*(got[valid] - point).T)
        assert np.allclose(found, expected)
        assert valid.sum() == len(expected) and not valid[len(expected) :].any()
        assert np.isnan(got[~valid]).all()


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
