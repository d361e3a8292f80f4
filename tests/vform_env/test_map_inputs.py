"""Bad map files give a one-line MapFormatError naming the file; good ones load as ROS documents.

Every file is generated in ``tmp_path`` and is a few bytes: the oversized maps are headers
that *claim* 10^12 cells, which the loaders must refuse before allocating anything.
"""

import struct
import zlib

import numpy as np
import pytest
from numpy.lib import format as npy_format
from PIL import Image

from vform_env.gridmap import MAX_MAP_CELLS, GridMap, MapFormatError

HUGE = (10**6, 10**6)  # 10^12 cells: a terabyte as bool


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_claiming(width: int, height: int) -> bytes:
    """A syntactically valid 8-bit grey PNG whose IHDR claims ``width x height`` pixels."""
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + _png_chunk(b"IEND", b"")
    )


def _npy_header(path, shape, descr="|b1", data=b"\0" * 64):
    with open(path, "wb") as f:
        npy_format.write_array_header_1_0(
            f, {"descr": descr, "fortran_order": False, "shape": shape}
        )
        f.write(data)


def _truncated_npy(path):
    np.save(path, np.zeros((40, 40), dtype=bool))
    path.write_bytes(path.read_bytes()[:-100])


def _npy_version_3(path):
    np.save(path, np.zeros((2, 2), dtype=bool))
    raw = bytearray(path.read_bytes())
    raw[6:8] = b"\x03\x00"  # the version bytes after the magic string
    path.write_bytes(bytes(raw))


NPY_CASES = {
    "empty file": (lambda p: p.write_bytes(b""), "empty file"),
    "truncated": (_truncated_npy, "truncated"),
    "structured dtype": (
        lambda p: np.save(p, np.zeros((3, 3), dtype=[("a", "<i4"), ("b", "<f8")])),
        "structured dtype",
    ),
    "object dtype": (lambda p: _npy_header(p, (2, 2), descr="|O"), "object dtype"),
    "string dtype": (lambda p: np.save(p, np.array([["a", "b"]])), "non-numeric dtype"),
    "complex dtype": (lambda p: np.save(p, np.zeros((2, 2), complex)), "non-numeric dtype"),
    "1-D": (lambda p: np.save(p, np.zeros(4, dtype=bool)), "2-D"),
    "3-D": (lambda p: np.save(p, np.zeros((2, 2, 2), dtype=bool)), "2-D"),
    "0-D": (lambda p: np.save(p, np.array(True)), "2-D"),
    "no cells": (lambda p: np.save(p, np.zeros((0, 3), dtype=bool)), "non-empty"),
    "header claims 10^12 cells": (lambda p: _npy_header(p, HUGE), "map size limit"),
    "header just above the limit": (
        lambda p: _npy_header(p, (1, MAX_MAP_CELLS + 1)),
        "MAX_MAP_CELLS",
    ),
    "not numpy": (lambda p: p.write_bytes(b"hello, not an array"), "not a .npy file"),
    "corrupt header": (
        lambda p: p.write_bytes(npy_format.magic(1, 0) + b"\x10\x00{'descr': <<<}    \n"),
        "corrupt .npy header",
    ),
    "format version 3": (_npy_version_3, "unsupported .npy format version"),
    "values other than 0 and 1": (lambda p: np.save(p, np.full((2, 2), 3)), "0 and 1"),
}


def _assert_names(exc_info, *paths):
    message = str(exc_info.value)
    assert "\n" not in message
    for path in paths:
        assert str(path) in message


@pytest.mark.parametrize("case", NPY_CASES, ids=str)
def test_bad_npy_files_are_refused_naming_the_file(tmp_path, case):
    write, expected = NPY_CASES[case]
    path = tmp_path / "map.npy"
    write(path)
    with pytest.raises(MapFormatError, match=expected) as exc_info:
        GridMap.load(path)
    _assert_names(exc_info, path)


def test_npy_size_is_checked_from_the_header_not_by_reading(tmp_path):
    # A header exactly at the limit passes the size check; the 64 data bytes do not hold
    # 10^8 cells, so the answer is "truncated", found from the file size alone.
    path = tmp_path / "limit.npy"
    _npy_header(path, (10**4, MAX_MAP_CELLS // 10**4))
    with pytest.raises(MapFormatError, match="truncated") as exc_info:
        GridMap.from_npy(path)
    assert "100,000,000 bytes" in str(exc_info.value) and "holds 64" in str(exc_info.value)


def _truncated_png(path):
    Image.fromarray(np.zeros((50, 50), np.uint8)).save(path)
    path.write_bytes(path.read_bytes()[:60])


def _png_without_iend(path):
    # Every pixel row is there (a decoder stops after the last one); only the end is cut.
    Image.fromarray(np.zeros((50, 50), np.uint8)).save(path)
    raw = path.read_bytes()
    path.write_bytes(raw[: raw.rfind(b"IEND") - 4])


def _png_with_a_bad_crc(path):
    Image.fromarray(np.zeros((50, 50), np.uint8)).save(path)
    raw = bytearray(path.read_bytes())
    end = raw.rfind(b"IEND")
    raw[end - 5] ^= 0xFF  # the last byte of the IDAT chunk's CRC
    path.write_bytes(bytes(raw))


IMAGE_CASES = {
    "png claiming 10^12 pixels": ("map.png", lambda p: p.write_bytes(_png_claiming(*HUGE))),
    # 1.2 * 10^8: under Pillow's own bomb limit, over MAX_MAP_CELLS.
    "png just over the limit": (
        "map.png",
        lambda p: p.write_bytes(_png_claiming(20_000, 6_000)),
    ),
    "pgm claiming 10^12 pixels": (
        "map.pgm",
        lambda p: p.write_bytes(b"P5\n1000000 1000000\n255\n" + b"\0" * 16),
    ),
    "truncated png": ("map.png", _truncated_png),
    "png without IEND": ("map.png", _png_without_iend),
    "png with a bad CRC": ("map.png", _png_with_a_bad_crc),
    "not a picture": ("map.png", lambda p: p.write_bytes(b"not a picture")),
    "empty picture": ("map.pgm", lambda p: p.write_bytes(b"")),
}
IMAGE_MESSAGES = {
    "png claiming 10^12 pixels": "map size limit",
    "png just over the limit": "exceeds the map size limit",
    "pgm claiming 10^12 pixels": "map size limit",
    "truncated png": "not a readable image",
    "png without IEND": "not a readable image",
    "png with a bad CRC": "not a readable image",
    "not a picture": "not a readable image",
    "empty picture": "not a readable image",
}


@pytest.mark.parametrize("case", IMAGE_CASES, ids=str)
def test_bad_images_are_refused_naming_the_file(tmp_path, case):
    name, write = IMAGE_CASES[case]
    path = tmp_path / name
    write(path)
    with pytest.raises(MapFormatError, match=IMAGE_MESSAGES[case]) as exc_info:
        GridMap.load(path)
    _assert_names(exc_info, path)


def test_bad_occupied_below_is_refused(tmp_path):
    path = tmp_path / "map.png"
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(path)
    with pytest.raises(MapFormatError, match="occupied_below") as exc_info:
        GridMap.from_image(path, occupied_below=1.5)
    _assert_names(exc_info, path)


GOOD = "image: map.pgm\nresolution: 0.5\norigin: [0.0, 0.0, 0.0]\n"
YAML_CASES = {
    "resolution a list": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: [1, 2]\n", "resolution"),
    "resolution null": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: null\n", "resolution"),
    "resolution true": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: true\n", "resolution"),
    "resolution negative": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: -1\n", "resolution"),
    "resolution zero": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: 0\n", "resolution"),
    "resolution NaN": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: .nan\n", "resolution"),
    "resolution inf": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: .inf\n", "resolution"),
    "resolution text": ("image: map.pgm\norigin: [0, 0, 0]\nresolution: abc\n", "resolution"),
    "origin with text": ("image: map.pgm\nresolution: 1\norigin: [0, 0, abc]\n", "origin"),
    "origin too short": ("image: map.pgm\nresolution: 1\norigin: [0, 0]\n", "origin"),
    "origin too long": ("image: map.pgm\nresolution: 1\norigin: [0, 0, 0, 0]\n", "origin"),
    "origin a number": ("image: map.pgm\nresolution: 1\norigin: 5\n", "origin"),
    "origin NaN": ("image: map.pgm\nresolution: 1\norigin: [0, .nan, 0]\n", "origin"),
    "origin bool": ("image: map.pgm\nresolution: 1\norigin: [true, 0, 0]\n", "origin"),
    "origin rotated": ("image: map.pgm\nresolution: 1\norigin: [0, 0, 0.5]\n", "rotated"),
    "invalid syntax": ("image: [map.pgm\nresolution: 1\n", "invalid YAML at line"),
    "a list": ("- 1\n- 2\n", "expected a mapping"),
    "a scalar": ("just text\n", "expected a mapping"),
    "empty": ("", "empty YAML"),
    "missing image": ("resolution: 1\norigin: [0, 0, 0]\n", "missing field 'image'"),
    "missing resolution": ("image: map.pgm\norigin: [0, 0, 0]\n", "missing field 'resolution'"),
    "missing origin": ("image: map.pgm\nresolution: 1\n", "missing field 'origin'"),
    "image not a string": ("image: 5\nresolution: 1\norigin: [0, 0, 0]\n", "image must be"),
    "image file missing": (
        "image: none.pgm\nresolution: 1\norigin: [0, 0, 0]\n",
        "image file not found",
    ),
    "image a directory": ("image: .\nresolution: 1\norigin: [0, 0, 0]\n", "is a directory"),
    "negate a string": (GOOD + "negate: 'no'\n", "negate must be 0 or 1"),
    "negate 2": (GOOD + "negate: 2\n", "negate must be 0 or 1"),
    "negate a float": (GOOD + "negate: 0.5\n", "negate must be 0 or 1"),
    "occupied_thresh above 1": (GOOD + "occupied_thresh: 1.5\n", "occupied_thresh"),
    "free_thresh negative": (GOOD + "free_thresh: -0.1\n", "free_thresh"),
    "occupied_thresh text": (GOOD + "occupied_thresh: high\n", "occupied_thresh"),
    "occupied <= free": (
        GOOD + "occupied_thresh: 0.2\nfree_thresh: 0.5\n",
        r"occupied_thresh \(0.2\) must be > free_thresh",
    ),
    "mode unknown": (GOOD + "mode: fancy\n", "mode must be one of trinary, scale, raw"),
    "mode a number": (GOOD + "mode: 3\n", "mode must be one of"),
    "mode capitalised": (GOOD + "mode: Trinary\n", "mode must be one of"),
    "image claims 10^12 pixels": (
        "image: huge.png\nresolution: 1\norigin: [0, 0, 0]\n",
        "map size limit",
    ),
}


@pytest.mark.parametrize("case", YAML_CASES, ids=str)
def test_bad_ros_yaml_is_refused_naming_the_file(tmp_path, case):
    text, expected = YAML_CASES[case]
    Image.fromarray(np.full((3, 4), 255, np.uint8)).save(tmp_path / "map.pgm")
    (tmp_path / "huge.png").write_bytes(_png_claiming(*HUGE))
    path = tmp_path / "map.yaml"
    path.write_text(text)
    with pytest.raises(MapFormatError, match=expected) as exc_info:
        GridMap.load(path)
    _assert_names(exc_info, path)


def test_non_utf8_yaml_is_refused(tmp_path):
    path = tmp_path / "map.yaml"
    path.write_bytes(b"image: \xe9t\xe9.pgm\nresolution: 1\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="not UTF-8") as exc_info:
        GridMap.load(path)
    _assert_names(exc_info, path)


def test_image_errors_name_the_yaml_and_the_image(tmp_path):
    (tmp_path / "huge.png").write_bytes(_png_claiming(*HUGE))
    path = tmp_path / "map.yaml"
    path.write_text("image: huge.png\nresolution: 1\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError) as exc_info:
        GridMap.load(path)
    _assert_names(exc_info, path, tmp_path / "huge.png")


@pytest.mark.parametrize("name", ["map.npy", "map.png", "map.pgm", "map.yaml"])
def test_a_directory_is_not_a_map(tmp_path, name):
    (tmp_path / name).mkdir()
    with pytest.raises(MapFormatError, match="is a directory") as exc_info:
        GridMap.load(tmp_path / name)
    _assert_names(exc_info, tmp_path / name)


@pytest.mark.parametrize("name", ["map.txt", "map", "map.jpeg"])
def test_unknown_extensions_are_refused(tmp_path, name):
    (tmp_path / name).write_bytes(b"x")
    with pytest.raises(MapFormatError, match="unknown map format") as exc_info:
        GridMap.load(tmp_path / name)
    _assert_names(exc_info, tmp_path / name)


# -- valid maps: the three ROS modes as map_server documents them ------------------------
# One row of grey pixels; with the defaults (occupied_thresh 0.65), p = (255 - v) / 255 is
# above 0.65 for v <= 89, and with negate, p = v / 255 is for v >= 166.
PIXELS = np.array([[0, 89, 90, 100, 128, 165, 166, 255]], dtype=np.uint8)


def _ros_map(tmp_path, extra: str, pixels=PIXELS, name="map.png") -> GridMap:
    Image.fromarray(pixels).save(tmp_path / name)
    (tmp_path / "map.yaml").write_text(
        f"image: {name}\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nfree_thresh: 0.196\n{extra}"
    )
    return GridMap.load(tmp_path / "map.yaml")


@pytest.mark.parametrize(
    ("extra", "occupied"),
    [
        ("", [1, 1, 0, 0, 0, 0, 0, 0]),
        ("mode: trinary\nnegate: 0\n", [1, 1, 0, 0, 0, 0, 0, 0]),
        ("negate: 1\n", [0, 0, 0, 0, 0, 0, 1, 1]),
        ("negate: true\n", [0, 0, 0, 0, 0, 0, 1, 1]),
        ("occupied_thresh: 0.9\n", [1, 0, 0, 0, 0, 0, 0, 0]),
        # scale: the same lethal cells, graded values in between stay below 100.
        ("mode: scale\n", [1, 1, 0, 0, 0, 0, 0, 0]),
        # raw: the pixel is the value; only 100 is lethal; negate does not apply.
        ("mode: raw\n", [0, 0, 0, 1, 0, 0, 0, 0]),
        ("mode: raw\nnegate: 1\n", [0, 0, 0, 1, 0, 0, 0, 0]),
    ],
)
def test_ros_modes_follow_map_server(tmp_path, extra, occupied):
    grid = _ros_map(tmp_path, extra)
    assert grid.occupancy[0].astype(int).tolist() == occupied
    assert grid.resolution == 0.5 and grid.origin == (-1.0, 2.0)


def test_scale_mode_treats_transparency_as_unknown_and_trinary_ignores_it(tmp_path):
    # Opaque black, transparent black, half-transparent black, opaque white.
    rgba = np.array(
        [[[0, 0, 0, 255], [0, 0, 0, 0], [0, 0, 0, 128], [255, 255, 255, 255]]], dtype=np.uint8
    )
    scale = _ros_map(tmp_path, "mode: scale\n", rgba)
    assert scale.occupancy[0].tolist() == [True, False, False, False]
    trinary = _ros_map(tmp_path, "mode: trinary\n", rgba)
    assert trinary.occupancy[0].tolist() == [True, True, True, False]


def test_ros_averages_colour_channels_while_plain_images_use_luma(tmp_path):
    # Pure green: channel mean 85, p = 0.667 > 0.65 for ROS; luma 150 (0.59) is light.
    green = np.array([[[0, 255, 0], [255, 255, 255]]], dtype=np.uint8)
    assert _ros_map(tmp_path, "", green).occupancy[0].tolist() == [True, False]
    assert GridMap.load(tmp_path / "map.png").occupancy[0].tolist() == [False, False]


def test_pgm_and_bmp_maps_load(tmp_path):
    picture = np.array([[0, 255], [255, 255]], dtype=np.uint8)  # top-left dark
    for name in ("map.pgm", "map.bmp"):
        Image.fromarray(picture).save(tmp_path / name)
        grid = GridMap.load(tmp_path / name)
        # Flipped: the picture's top row is the map's last row.
        assert grid.occupancy.tolist() == [[False, False], [True, False]]


def test_valid_npy_variants_load(tmp_path):
    occupancy = np.zeros((3, 4), dtype=bool)
    occupancy[0, 1] = occupancy[2, 3] = True
    variants = {
        "bool": occupancy,
        "int8": occupancy.astype(np.int8),
        "big-endian int": occupancy.astype(">i4"),
        "float": occupancy.astype(float),
        "fortran order": np.asfortranarray(occupancy),
    }
    for name, array in variants.items():
        path = tmp_path / f"{name}.npy"
        np.save(path, array)
        assert np.array_equal(GridMap.load(path).occupancy, occupancy), name


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"occupancy": np.broadcast_to(np.zeros((1, 1), bool), (10**5, 10**4))}, "MAX_MAP_CELLS"),
        ({"occupancy": np.array([[None, 1]], dtype=object)}, "dtype object"),
        ({"occupancy": np.zeros((2, 2), complex)}, "dtype complex"),
        ({"resolution": [1, 2]}, "resolution"),
        ({"resolution": True}, "resolution"),
        ({"resolution": "1"}, "resolution"),
        ({"resolution": 10**400}, "resolution"),
        ({"origin": "ab"}, "origin"),
        ({"origin": (1.0,)}, "origin"),
        ({"origin": (0.0, float("nan"))}, "origin"),
        ({"origin": (1e308, 0.0), "resolution": 1e308}, "extent"),
    ],
)
def test_programmatic_maps_are_checked_too(kwargs, field):
    # The oversized one is a broadcast view: 10^9 cells that cost no memory unless copied.
    arguments = {"occupancy": np.zeros((2, 2), dtype=bool), **kwargs}
    with pytest.raises(ValueError, match=field) as exc_info:
        GridMap(**arguments)
    assert "\n" not in str(exc_info.value)
