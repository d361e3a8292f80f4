"""Map files: reading ``.npy`` arrays, pictures and ROS ``map_server`` YAML safely.

Everything here returns plain arrays and dicts; :class:`vform_env.gridmap.GridMap` builds the
map from them. Each reader checks a file's declared size against :data:`MAX_MAP_CELLS` before
it allocates, and every failure is a one-line :class:`MapFormatError` that names the file.
"""

from __future__ import annotations

import math
import os
import struct
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.lib import format as npy_format
from PIL import Image

from vform_model.validation import is_real, shown

__all__ = [
    "MAX_MAP_CELLS",
    "MAX_YAML_BYTES",
    "ROS_MODES",
    "MapFormatError",
    "check_cells",
    "check_file",
    "read_npy",
    "read_pixels",
    "ros_meta",
]

MAX_MAP_CELLS = 10**8
"""The most cells a map may have: 10^4 x 10^4, i.e. 100 MB as bool, plus about 0.25 bytes per
cell for the obstacle index (:mod:`vform_env.gridindex`). Generous for robot maps (a 0.05 m
ROS map of 500 m x 500 m fits) while a corrupt header claiming 10^12 cells is refused before
the loader tries to allocate a terabyte. (Planning needs more: A* holds ~41 bytes per cell.)"""
MAX_YAML_BYTES = 1 << 20
"""A ROS map YAML holds a handful of fields; anything above 1 MiB is not one."""
ROS_MODES = ("trinary", "scale", "raw")
"""The ``mode`` values ROS ``map_server`` documents (``trinary`` is the default)."""
# What Pillow raises on a damaged picture besides OSError: its decoders surface parse errors
# as these, and a bad zlib stream as zlib.error.
_IMAGE_ERRORS = (OSError, ValueError, SyntaxError, EOFError, struct.error, zlib.error)
_NPY_HEADER_READERS = {  # format 3.0 only differs for non-Latin-1 structured field names
    (1, 0): npy_format.read_array_header_1_0,
    (2, 0): npy_format.read_array_header_2_0,
}
_ROS_DEFAULTS = {"negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary"}
_ROS_RULES = (  # (field, check, requirement), in the order they are checked
    ("image", lambda v: isinstance(v, str) and v.strip() != "" and "\0" not in v, "a file name"),
    ("resolution", lambda v: is_real(v) and v > 0, "a positive number"),
    (
        "origin",
        lambda v: isinstance(v, list) and len(v) == 3 and all(map(is_real, v)),
        "[x, y, yaw]",
    ),
    # ROS reads negate as an int; a string such as 'no' is a typo that would silently mean 1.
    ("negate", lambda v: isinstance(v, int) and v in (0, 1), "0 or 1"),
    ("occupied_thresh", lambda v: is_real(v) and 0 <= v <= 1, "a number in [0, 1]"),
    ("free_thresh", lambda v: is_real(v) and 0 <= v <= 1, "a number in [0, 1]"),
    ("mode", lambda v: isinstance(v, str) and v in ROS_MODES, "one of " + ", ".join(ROS_MODES)),
)


class MapFormatError(ValueError):
    """A map file is missing, unreadable, or not an occupancy grid."""


def one_line(text: object, limit: int = 200) -> str:
    """``text`` with its whitespace collapsed and cut to ``limit`` characters."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def check_file(path: str | Path, what: str = "map file") -> Path:
    path = Path(path)
    if path.is_dir():
        raise MapFormatError(f"{path}: is a directory, not a file")
    if not path.exists():
        raise MapFormatError(f"{what} not found: {path}")
    if not path.is_file():
        raise MapFormatError(f"{path}: not a regular file")
    return path


def check_cells(path: Path, shape: tuple[int, ...], what: str) -> None:
    cells = math.prod(shape)
    if cells > MAX_MAP_CELLS:
        raise MapFormatError(
            f"{path}: {what} of {' x '.join(map(str, shape))} = {cells:,} cells exceeds the "
            f"map size limit of {MAX_MAP_CELLS:,} cells (MAX_MAP_CELLS)"
        )


def read_npy(path: Path) -> np.ndarray:
    """The array of a ``.npy`` file, its header validated before the data is read."""
    try:
        with path.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise MapFormatError(f"{path}: empty file, not a .npy array")
            try:
                version = npy_format.read_magic(f)
            except ValueError as exc:
                raise MapFormatError(f"{path}: not a .npy file ({one_line(exc)})") from exc
            if version not in _NPY_HEADER_READERS:  # 3.0 only holds non-Latin-1 field names
                raise MapFormatError(f"{path}: unsupported .npy format version {version}")
            try:
                shape, fortran, dtype = _NPY_HEADER_READERS[version](f)
            except (ValueError, TypeError, SyntaxError, EOFError) as exc:
                raise MapFormatError(f"{path}: corrupt .npy header ({one_line(exc)})") from exc
            if dtype.kind not in "biuf":  # structured and sub-array dtypes are kind "V"
                kind = {"O": "object", "V": "structured"}.get(dtype.kind, "non-numeric")
                raise MapFormatError(
                    f"{path}: {kind} dtype {dtype} is not an occupancy grid (save a 2-D bool array)"
                )
            if len(shape) != 2:
                raise MapFormatError(f"{path}: a map is a 2-D array, got shape {shape}")
            check_cells(path, shape, "array")
            need, held = math.prod(shape) * dtype.itemsize, size - f.tell()
            # Checked from the file size, not by reading: read(need) would allocate need bytes.
            if held >= need:
                data = f.read(need)
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if held < need or len(data) < need:
        raise MapFormatError(
            f"{path}: truncated: the header promises a {shape} {dtype} array ({need:,} bytes "
            f"of data), the file holds {held:,}"
        )
    return np.frombuffer(data, dtype).reshape(shape, order="F" if fortran else "C")


def read_pixels(path: Path, ros: bool) -> tuple[np.ndarray, int, np.ndarray | None]:
    """A picture's size-checked pixels: ``(sum of colour channels, channels, alpha)``.

    Without ``ros`` the one channel is the luma. Pillow opens lazily, so the size is known
    from the header before anything is decoded.
    """
    try:
        with warnings.catch_warnings():
            # Pillow warns from 89M pixels; the limit that applies here is MAX_MAP_CELLS.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                check_cells(path, image.size[::-1], "image")
                if not ros or image.mode not in ("L", "LA", "RGB", "RGBA", "P", "PA"):
                    pixels = np.asarray(image.convert("L"))
                else:
                    pixels = np.asarray(image.convert("RGBA") if "P" in image.mode else image)
                kind = image.format
            if kind == "PNG":
                # Decoding stops at the last pixel row: a file cut after it (no IEND) or with
                # a damaged chunk decodes all the same. verify() reads every chunk's CRC.
                with Image.open(path) as again:
                    again.verify()
    except MapFormatError:
        raise
    except Image.DecompressionBombError as exc:
        raise MapFormatError(
            f"{path}: image too large ({one_line(exc)}); the map size limit is "
            f"{MAX_MAP_CELLS:,} cells (MAX_MAP_CELLS)"
        ) from exc
    except _IMAGE_ERRORS as exc:
        raise MapFormatError(f"{path}: not a readable image ({one_line(exc)})") from exc
    has_alpha = pixels.ndim == 3 and pixels.shape[2] in (2, 4)
    colour = pixels[..., : pixels.shape[2] - has_alpha] if pixels.ndim == 3 else pixels[..., None]
    alpha = pixels[..., -1] if has_alpha else None
    return colour.sum(axis=2, dtype=np.uint16), colour.shape[2], alpha


def ros_meta(path: Path) -> dict[str, Any]:
    """The validated fields of a ROS map YAML, defaults filled in (see ``from_ros_yaml``)."""
    try:
        size = path.stat().st_size
        if size > MAX_YAML_BYTES:
            raise MapFormatError(f"{path}: {size:,} bytes is too large for a map YAML")
        meta = yaml.safe_load(path.read_bytes().decode("utf-8-sig"))
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise MapFormatError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason})") from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or exc
        raise MapFormatError(f"{path}: invalid YAML{where}: {one_line(problem)}") from exc
    except RecursionError as exc:
        raise MapFormatError(f"{path}: YAML nested too deeply") from exc
    if meta is None:
        raise MapFormatError(f"{path}: empty YAML, expected the map_server fields")
    if not isinstance(meta, dict):
        raise MapFormatError(
            f"{path}: expected a mapping of map_server fields, got {type(meta).__name__}"
        )
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapFormatError(f"{path}: missing field {key!r}")
    meta = {**_ROS_DEFAULTS, **meta}
    for key, ok, requirement in _ROS_RULES:
        if not ok(meta[key]):
            raise MapFormatError(f"{path}: {key} must be {requirement}, got {shown(meta[key])}")
    if meta["origin"][2] != 0:
        raise MapFormatError(
            f"{path}: rotated maps (origin yaw {meta['origin'][2]}) are not supported"
        )
    if meta["occupied_thresh"] <= meta["free_thresh"]:
        raise MapFormatError(
            f"{path}: occupied_thresh ({meta['occupied_thresh']}) must be > free_thresh "
            f"({meta['free_thresh']})"
        )
    return meta
