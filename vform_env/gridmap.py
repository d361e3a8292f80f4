"""Occupancy grid maps.

Convention, used everywhere in vform: ``occupancy[row, col]`` is ``True`` for an occupied
cell; ``row`` runs along world ``y`` and ``col`` along world ``x``; cell ``(0, 0)`` has its
lower-left corner at ``origin``; each cell is ``resolution`` map units wide (default 1).
So cell ``(r, c)`` covers ``x in [ox + c*res, ox + (c+1)*res)``,
``y in [oy + r*res, oy + (r+1)*res)`` and its centre is
``(ox + (c + 0.5) res, oy + (r + 0.5) res)``.

Images are stored top row first, so PNG / PGM maps are flipped vertically on load: the
bottom row of the picture becomes row 0 (world ``y`` grows upward). Dark pixels are occupied.

No map may have more than :data:`MAX_MAP_CELLS` cells, whether built in code or loaded; the
loaders read the size from the ``.npy`` header or the image header and refuse an oversized
map *before* allocating it. Every loader error is a one-line :class:`MapFormatError` that
names the file.

Obstacle queries (nearest cells, clearance) are exact ring scans over a block index of the
grid (:mod:`vform_env.gridindex`, ~0.25 bytes per cell, built in milliseconds): their cost
follows the distance to the nearest obstacles, not the size of the map or the number of
occupied cells.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vform_env.gridindex import (
    block_index,
    cells_in_disc,
    clearance_kernel,
    nearest_kernel,
)
from vform_env.mapfiles import (
    MAX_MAP_CELLS,
    MAX_YAML_BYTES,
    ROS_MODES,
    MapFormatError,
    check_file,
    read_npy,
    read_pixels,
    ros_meta,
)
from vform_model.validation import is_real, require, shown

__all__ = ["MAX_MAP_CELLS", "MAX_YAML_BYTES", "ROS_MODES", "GridMap", "MapFormatError"]


@dataclass(frozen=True, eq=False)
class GridMap:
    """An immutable occupancy grid with world <-> cell conversion and obstacle queries.

    Attributes:
        occupancy: ``(rows, cols)`` bool array, ``True`` = occupied.
        resolution: Cell size [map units per cell], > 0.
        origin: World position of the lower-left corner of cell ``(0, 0)`` [map units].
    """

    occupancy: np.ndarray
    resolution: float = 1.0
    origin: tuple[float, float] = (0.0, 0.0)
    # The obstacle index (vform_env.gridindex): ~0.25 bytes per cell, where a KD-tree of the
    # occupied centres took ~40 bytes per occupied cell.
    _index: tuple = field(init=False, repr=False)
    _any: bool = field(init=False, repr=False)
    _derived: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        grid = np.asarray(self.occupancy)
        if grid.ndim != 2 or grid.size == 0:
            raise ValueError(f"occupancy must be a non-empty 2-D array, got shape {grid.shape}")
        if grid.size > MAX_MAP_CELLS:  # before the copies and the obstacle index below
            raise ValueError(
                f"occupancy of {grid.shape[0]} x {grid.shape[1]} = {grid.size:,} cells exceeds "
                f"the map size limit of {MAX_MAP_CELLS:,} cells (MAX_MAP_CELLS)"
            )
        if grid.dtype.kind not in "biuf":
            raise ValueError(f"occupancy must be boolean or 0/1 numbers, got dtype {grid.dtype}")
        if grid.dtype != bool:
            if not np.isin(grid, (0, 1)).all():
                raise ValueError("occupancy must be boolean or contain only 0 and 1")
            grid = grid.astype(bool)
        grid = np.array(grid, dtype=bool, copy=True)
        grid.setflags(write=False)
        resolution = self.resolution
        require(
            "resolution", is_real(resolution) and resolution > 0, "a positive number", resolution
        )
        origin = tuple(self.origin) if np.ndim(self.origin) == 1 else ()
        two_numbers = len(origin) == 2 and all(is_real(v) for v in origin)
        require("origin", two_numbers, "two finite numbers", self.origin)
        origin = (float(origin[0]), float(origin[1]))
        far = (
            origin[0] + grid.shape[1] * self.resolution,
            origin[1] + grid.shape[0] * self.resolution,
        )
        if not np.all(np.isfinite(far)):
            raise ValueError(
                f"the map's extent overflows: origin {origin}, resolution {self.resolution}"
            )
        object.__setattr__(self, "occupancy", grid)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", origin)
        bits, counts, empty = block_index(grid)
        object.__setattr__(self, "_index", (bits, counts, empty, grid.shape[1]))
        object.__setattr__(self, "_any", bool(counts.any()))
        object.__setattr__(self, "_derived", {})

    def derived(self, name: str, compute: Callable[[], Any]) -> Any:
        """``compute()``, evaluated on the first call for ``name`` and kept with the map.

        For data that only depends on this immutable map and is needed again and again, such
        as the rectangles a :class:`~vform_env.world.World` covers the obstacles with at every
        reset: a big map then pays for them once. The result must not be modified, unless it
        is a pool its owner takes from and gives back to (the World's free obstacle shapes).
        """
        if name not in self._derived:
            self._derived[name] = compute()
        return self._derived[name]

    # -- pickling: the index and derived data are rebuilt rather than serialised ---------
    def __getstate__(self) -> dict:
        return {"occupancy": self.occupancy, "resolution": self.resolution, "origin": self.origin}

    def __setstate__(self, state: dict) -> None:
        object.__setattr__(self, "occupancy", state["occupancy"])
        object.__setattr__(self, "resolution", state["resolution"])
        object.__setattr__(self, "origin", state["origin"])
        self.__post_init__()

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, GridMap)
            and self.resolution == other.resolution
            and self.origin == other.origin
            and np.array_equal(self.occupancy, other.occupancy)
        )

    __hash__ = None  # type: ignore[assignment]

    # -- geometry --------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return self.occupancy.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the map in world units."""
        rows, cols = self.shape
        ox, oy = self.origin
        return ox, ox + cols * self.resolution, oy, oy + rows * self.resolution

    @property
    def index_nbytes(self) -> int:
        """Bytes held by the obstacle index (``vform_env.gridindex``), about 0.25 per cell."""
        return sum(part.nbytes for part in self._index[:3])

    @property
    def occupied_centres(self) -> np.ndarray:
        """``(M, 2)`` world centres of the occupied cells, row-major order (read-only)."""
        return self.derived("occupied_centres", self._occupied_centres)

    def _occupied_centres(self) -> np.ndarray:
        centres = self.cell_centre(*np.nonzero(self.occupancy))
        centres.setflags(write=False)
        return centres

    def cell_centre(self, rows: np.ndarray | int, cols: np.ndarray | int) -> np.ndarray:
        """World centres ``(..., 2)`` of cells ``(rows, cols)``."""
        rows = np.asarray(rows, dtype=float)
        cols = np.asarray(cols, dtype=float)
        ox, oy = self.origin
        return np.stack(
            (ox + (cols + 0.5) * self.resolution, oy + (rows + 0.5) * self.resolution), axis=-1
        )

    def world_to_cell(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices ``(rows, cols)`` containing world points ``(..., 2)`` (not clipped)."""
        points = np.asarray(points, dtype=float)
        ox, oy = self.origin
        cols = np.floor((points[..., 0] - ox) / self.resolution).astype(np.int64)
        rows = np.floor((points[..., 1] - oy) / self.resolution).astype(np.int64)
        return rows, cols

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether world points ``(..., 2)`` lie inside the map."""
        rows, cols = self.world_to_cell(points)
        r, c = self.shape
        return (rows >= 0) & (rows < r) & (cols >= 0) & (cols < c)

    def is_occupied(self, points: np.ndarray) -> np.ndarray:
        """Whether world points ``(..., 2)`` fall in an occupied cell (outside counts as free)."""
        rows, cols = self.world_to_cell(points)
        inside = self.contains(points)
        out = np.zeros(np.shape(rows), dtype=bool)
        out[inside] = self.occupancy[rows[inside], cols[inside]]
        return out

    # -- obstacle queries --------------------------------------------------------------
    # Exact answers from ring scans over the block counts (vform_env.gridindex): the cells
    # ranked by d2 = dx**2 + dy**2, ties in row-major order.
    def kernel_args(self) -> tuple:
        """The index arrays, resolution and origin, as the gridindex kernels take them."""
        return *self._index, self.resolution, *self.origin

    def cells_within(self, point: np.ndarray, radius: float) -> np.ndarray:
        """``(m, 2)`` centres of occupied cells within ``radius`` of ``point``, nearest first.

        Ties keep row-major order; a cell exactly at ``radius`` is included.
        """
        point = np.asarray(point, dtype=float)
        if not self._any or not np.all(np.isfinite(point)) or not radius >= 0:
            return np.empty((0, 2))
        bits, counts, _, cols = self._index
        x, y = float(point[0]), float(point[1])
        flat = cells_in_disc(bits, counts, cols, self.resolution, *self.origin, x, y, float(radius))
        cells = self.cell_centre(*np.divmod(flat, self.shape[1]))
        order = np.argsort(np.hypot(*(cells - point).T), kind="stable")
        return cells[order]

    def nearest_cells(
        self, points: np.ndarray, k: int, max_distance: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest occupied cell centres to each point, padded.

        Args:
            points: ``(P, 2)`` query points.
            k: Number of cells per point.
            max_distance: Cells farther than this are left out [map units]; ``inf`` (or NaN)
                searches the whole map.

        Returns:
            ``(centres, mask)``: ``(P, k, 2)`` centres, nearest first (ties in row-major
            order), and ``(P, k)`` bool mask, ``False`` for padding (whose centres are NaN).
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        centres = np.full((len(points), k, 2), np.nan)
        if not self._any or k == 0:
            return centres, np.zeros((len(points), k), dtype=bool)
        radius = float(max_distance) if np.isfinite(max_distance) else np.inf
        counts = np.zeros(len(points), dtype=np.int64)
        self.nearest_cells_into(points, radius, centres, counts)
        return centres, np.arange(k) < counts[:, None]

    def nearest_cells_into(
        self, points: np.ndarray, radius: float, centres: np.ndarray, counts: np.ndarray
    ) -> None:
        """:meth:`nearest_cells` into preallocated arrays, for hot loops.

        Args:
            points: ``(P, 2)`` float64 query points.
            radius: Search radius [map units] (``inf``: the whole map).
            centres: ``(P, k, 2)`` float64 output; row ``p`` starts with ``counts[p]``
                centres, nearest first; the rest is left as it was.
            counts: ``(P,)`` int64 output.
        """
        nearest_kernel(*self.kernel_args(), points, radius, centres, counts)

    def clearance(self, points: np.ndarray, radius: float = 0.0) -> np.ndarray:
        """Distance from discs at ``points`` to the nearest occupied cell's square.

        Args:
            points: ``(..., 2)`` disc centres.
            radius: Disc radius [map units].

        Returns:
            ``(...)`` distances [map units], negative where the disc overlaps a cell, ``inf``
            on a map with no obstacles.
        """
        points = np.asarray(points, dtype=float)
        if not self._any:
            return np.full(points.shape[:-1], np.inf)
        flat = np.ascontiguousarray(points.reshape(-1, 2))
        dist = np.empty(len(flat))
        clearance_kernel(*self.kernel_args(), flat, dist)
        return (dist - radius).reshape(points.shape[:-1])

    def with_cells(self, cells: np.ndarray) -> GridMap:
        """A copy with the given ``(K, 2)`` ``(row, col)`` cells set occupied."""
        grid = self.occupancy.copy()
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        grid[cells[:, 0], cells[:, 1]] = True
        return GridMap(grid, self.resolution, self.origin)

    # -- loading -------------------------------------------------------------------------
    @classmethod
    def from_npy(cls, path: str | Path, resolution: float = 1.0, origin=(0.0, 0.0)) -> GridMap:
        """Loads a 2-D bool / 0-1 numeric array saved with ``numpy.save`` (row 0 = lowest y).

        The header's dtype and shape, :data:`MAX_MAP_CELLS` and the data length are checked
        before any data is read; no pickles are loaded.
        """
        path = check_file(path)
        return _build(cls, path, read_npy(path), resolution, origin)

    @classmethod
    def from_image(
        cls,
        path: str | Path,
        resolution: float = 1.0,
        origin=(0.0, 0.0),
        occupied_below: float = 0.5,
    ) -> GridMap:
        """Loads a PNG / PGM picture: pixels darker than ``occupied_below`` (0..1) are occupied.

        Darkness is the picture's luma (Pillow's ``"L"`` conversion). The picture is flipped so
        that its bottom row becomes row 0; its size is checked against :data:`MAX_MAP_CELLS`
        from the header, before the pixels are decoded.
        """
        path = check_file(path)
        if not is_real(occupied_below) or not 0 <= occupied_below <= 1:
            raise MapFormatError(
                f"{path}: occupied_below must be in [0, 1], got {shown(occupied_below)}"
            )
        total, _, _ = read_pixels(path, ros=False)
        # A lookup table keeps the test exactly ``v / 255 < occupied_below`` without a float
        # copy of the whole picture.
        dark = np.arange(256) / 255.0 < occupied_below
        return _build(cls, path, np.flipud(dark[total]), resolution, origin)

    @classmethod
    def from_ros_yaml(cls, path: str | Path) -> GridMap:
        """Loads a ROS ``map_server`` map: a YAML file naming an image, resolution, origin.

        Fields, as ``map_server`` documents them: ``image`` (relative to the YAML file),
        ``resolution`` (> 0), ``origin`` ``[x, y, yaw]`` (yaw must be 0 here), and optional
        ``negate`` (0 or 1, default 0), ``occupied_thresh`` > ``free_thresh`` (both in [0, 1],
        default 0.65 and 0.196) and ``mode`` (one of :data:`ROS_MODES`, default ``trinary``).

        A pixel's colour channels are averaged to ``x`` (alpha left out) and
        ``p = (255 - x) / 255``, or ``x / 255`` when negated. ``trinary``: 100 (occupied) where
        ``p > occupied_thresh``, 0 where ``p < free_thresh``, unknown otherwise; ``scale``: the
        same, but a transparent pixel is unknown and in-between pixels get graded values
        below 100; ``raw``: the value is ``x`` itself (0..100, unknown above; negate and the
        thresholds do not apply). The grid is boolean: a cell is occupied where map_server
        would publish 100 (lethal), free otherwise, unknown cells included.
        """
        path = check_file(path)
        meta = ros_meta(path)
        try:
            image_path = check_file(path.parent / meta["image"], "image file")
            total, channels, alpha = read_pixels(image_path, ros=True)
        except MapFormatError as exc:
            raise MapFormatError(f"{path}: {exc}") from exc
        x = np.arange(255 * channels + 1) / channels  # every possible channel average
        if meta["mode"] == "raw":
            lethal = np.rint(x) == 100
        else:
            p = x / 255.0 if meta["negate"] else (255.0 - x) / 255.0
            lethal = p > meta["occupied_thresh"]
        occupied = lethal[total]
        if meta["mode"] == "scale" and alpha is not None:
            occupied &= alpha == 255
        origin = (meta["origin"][0], meta["origin"][1])
        return _build(cls, path, np.flipud(occupied), meta["resolution"], origin)

    @classmethod
    def load(cls, path: str | Path, resolution: float = 1.0, origin=(0.0, 0.0)) -> GridMap:
        """Loads ``.npy``, ``.png`` / ``.pgm`` / ``.bmp`` or ROS ``.yaml`` maps by extension."""
        suffix = Path(path).suffix.lower()
        if suffix == ".npy":
            return cls.from_npy(path, resolution, origin)
        if suffix in (".png", ".pgm", ".bmp"):
            return cls.from_image(path, resolution, origin)
        if suffix in (".yaml", ".yml"):
            return cls.from_ros_yaml(path)
        raise MapFormatError(
            f"{path}: unknown map format {suffix!r} (use .npy, .png, .pgm, .bmp, .yaml)"
        )


def _build(cls: type[GridMap], path: Path, grid: np.ndarray, resolution, origin) -> GridMap:
    try:
        return cls(grid, resolution, origin)
    except ValueError as exc:
        raise MapFormatError(f"{path}: {exc}") from exc
