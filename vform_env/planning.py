"""The leader's path: A* on the occupancy grid, smoothed by CHOMP (paper section 4.1.1).

Pure module: numpy, scipy and numba only. The pipeline is

1. :func:`inflate` grows the obstacles by the requested clearance,
2. :func:`astar` finds the shortest 8-connected cell path that never enters an inflated
   cell and never cuts a corner,
3. :func:`~vform_env.planning_chomp.chomp` smooths it (covariant gradient descent on a
   smoothness + obstacle functional) without losing the clearance the A* path had,
4. :func:`plan_reference` hands the smooth path to
   :func:`vform_env.trajectory.time_parameterize`, which limits speed by curvature, yaw rate
   and the outermost follower's speed. The scenarios stop at :func:`plan_path`: a
   :class:`~vform_env.scenario.Scenario` keeps the smooth path and times it for the
   formation actually flown (:meth:`~vform_env.scenario.Scenario.reference`).

Distances follow :func:`inflate` everywhere: the clearance of a point is its Euclidean
distance to the nearest *centre* of an occupied cell, in map units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.ndimage import distance_transform_edt

from vform_env.gridmap import GridMap
from vform_env.planning_chomp import ChompConfig, chomp, obstacle_distance, resample_count
from vform_env.trajectory import ReferenceTrajectory, time_parameterize

__all__ = [
    "PAPER_CLEARANCE",
    "PLANNING_CLEARANCE",
    "AStarPath",
    "ChompConfig",
    "NoPathError",
    "PlannedPath",
    "astar",
    "chomp",
    "inflate",
    "obstacle_distance",
    "plan_path",
    "plan_reference",
    "raw_polyline",
    "resample_count",
]

# The leader's path keeps this far from obstacle cells [map units, paper units]: the
# barrier's r_obs (2.5) plus a margin, so the reference itself never asks a robot into the
# barrier band.
PLANNING_CLEARANCE = 3.0
# A scenario may plan for the whole V instead: the barrier radius plus the V's half-width
# (2.83 for the default five robots), so that only extra obstacles make it deviate.
PAPER_CLEARANCE = 5.0


class NoPathError(ValueError):
    """No collision-free path joins the start and the goal at the requested clearance."""


@dataclass(frozen=True, eq=False)
class AStarPath:
    """A shortest grid path.

    Attributes:
        cells: ``(K, 2)`` int ``(row, col)`` cells from the start cell to the goal cell.
        points: ``(K, 2)`` world centres of those cells [map units].
        length: Path length through the cell centres [map units].
    """

    cells: np.ndarray
    points: np.ndarray
    length: float


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """A planned leader path.

    Attributes:
        astar: The raw grid path.
        smooth: ``(K, 2)`` CHOMP-smoothed world points from the exact start to the exact
            goal, evenly spaced along the arc (up to local clearance repairs, see
            :func:`~vform_env.planning_chomp.chomp`) [map units].
    """

    astar: AStarPath
    smooth: np.ndarray

    @property
    def length(self) -> float:
        """Length of the smooth path [map units]."""
        return float(np.sum(np.hypot(*np.diff(self.smooth, axis=0).T)))


# -- obstacles -------------------------------------------------------------------------
def inflate(grid: GridMap, clearance: float) -> np.ndarray:
    """Cells too close to an obstacle for a path that must keep ``clearance``.

    Args:
        grid: The map.
        clearance: Required distance from the path to any occupied cell centre [map units],
            ``>= 0``.

    Returns:
        ``(rows, cols)`` bool array: occupied cells, and free cells whose centre is closer
        than ``clearance`` to an occupied cell's centre. A cell exactly at ``clearance`` stays
        free, so every free centre passes the same ``distance >= clearance`` test that the
        smoothed path must pass. ``clearance = 0`` returns the occupancy itself.
    """
    clearance = _check_clearance(clearance)
    occupied = grid.occupancy
    if clearance == 0.0 or not occupied.any():
        return occupied.copy()
    distance = distance_transform_edt(~occupied, sampling=grid.resolution)
    # A relative tolerance keeps cells at exactly the clearance (sqrt(2) res, 2 res, ...)
    # free despite rounding in the transform.
    return occupied | (distance < clearance - 1e-9 * grid.resolution)


def _check_clearance(clearance: float) -> float:
    clearance = float(clearance)
    if not np.isfinite(clearance) or clearance < 0:
        raise ValueError(f"clearance must be finite and >= 0, got {clearance!r}")
    return clearance


def _locate(grid: GridMap, blocked: np.ndarray, point, name: str, clearance: float):
    """The ``(row, col)`` of ``point``, or a ``ValueError`` saying why it cannot be used."""
    xy = np.asarray(point, dtype=float)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise ValueError(f"{name} must be a finite (x, y) point, got {point!r}")
    rows, cols = grid.world_to_cell(xy)
    row, col = int(rows), int(cols)
    where = f"{name} ({xy[0]:g}, {xy[1]:g}) in cell (row {row}, col {col})"
    if not bool(grid.contains(xy)):
        xmin, xmax, ymin, ymax = grid.extent
        raise ValueError(
            f"{where} is outside the map (x in [{xmin:g}, {xmax:g}), y in [{ymin:g}, {ymax:g}), "
            f"{grid.shape[0]} x {grid.shape[1]} cells)"
        )
    if grid.occupancy[row, col]:
        raise ValueError(f"{where} is inside an obstacle (occupied cell)")
    if blocked[row, col]:
        raise ValueError(
            f"{where} is inside the inflated obstacle zone: the cell centre is closer than "
            f"the clearance {clearance:g} to an occupied cell"
        )
    return row, col


# -- A* --------------------------------------------------------------------------------
# Neighbour order fixes the tie breaking; orthogonal moves first.
_MOVES = np.array(
    [[0, 1], [1, 0], [0, -1], [-1, 0], [1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.int64
)
_MOVES.setflags(write=False)


@numba.njit(cache=True)
def _heap_less(f, h, seq, a, b):
    # Lower f first; among equal f the node nearer the goal (lower h), then the older entry,
    # which makes the search deterministic.
    if f[a] != f[b]:
        return f[a] < f[b]
    if h[a] != h[b]:
        return h[a] < h[b]
    return seq[a] < seq[b]


@numba.njit(cache=True)
def _sift_up(heap, pos, f, h, seq, i):
    node = heap[i]
    while i > 0:
        up = (i - 1) >> 1
        other = heap[up]
        if not _heap_less(f, h, seq, node, other):
            break
        heap[i] = other
        pos[other] = i
        i = up
    heap[i] = node
    pos[node] = i


@numba.njit(cache=True)
def _sift_down(heap, pos, f, h, seq, size, i):
    node = heap[i]
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        if right < size and _heap_less(f, h, seq, heap[right], heap[child]):
            child = right
        if not _heap_less(f, h, seq, heap[child], node):
            break
        heap[i] = heap[child]
        pos[heap[i]] = i
        i = child
    heap[i] = node
    pos[node] = i


@numba.njit(cache=True)
def _astar_kernel(blocked, moves, start_row, start_col, goal_row, goal_col):
    """8-connected A* in cell units; returns ``(parent, cost)``, ``cost = inf`` if unreachable.

    An indexed binary heap with decrease-key keeps the memory at O(cells) and each node in
    the open list at most once. Node indices, insertion counters and heap slots are int32
    (a map has at most ``MAX_MAP_CELLS`` = 10^8 < 2^31 cells): 41 bytes per cell instead of
    57, i.e. 70 MB instead of 97 MB on a 1674 x 1006 map.
    """
    rows, cols = blocked.shape
    n = rows * cols
    g = np.full(n, np.inf)
    f = np.full(n, np.inf)
    h = np.zeros(n)
    seq = np.zeros(n, dtype=np.int32)
    parent = np.full(n, -1, dtype=np.int32)
    closed = np.zeros(n, dtype=np.bool_)
    pos = np.full(n, -1, dtype=np.int32)
    heap = np.empty(n, dtype=np.int32)
    diag_extra = np.sqrt(2.0) - 1.0
    start = start_row * cols + start_col
    goal = goal_row * cols + goal_col
    g[start] = 0.0
    dr, dc = abs(start_row - goal_row), abs(start_col - goal_col)
    h[start] = max(dr, dc) + diag_extra * min(dr, dc)
    f[start] = h[start]
    heap[0] = start
    pos[start] = 0
    size = 1
    counter = 1
    while size > 0:
        node = heap[0]
        size -= 1
        pos[node] = -1
        if size > 0:
            heap[0] = heap[size]
            pos[heap[0]] = 0
            _sift_down(heap, pos, f, h, seq, size, 0)
        closed[node] = True
        if node == goal:
            return parent, g[goal]
        r, c = node // cols, node % cols
        for k in range(8):
            mr, mc = moves[k, 0], moves[k, 1]
            nr, nc = r + mr, c + mc
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols or blocked[nr, nc]:
                continue
            if mr != 0 and mc != 0:
                # No corner cutting: both orthogonal cells beside the diagonal must be free.
                if blocked[r + mr, c] or blocked[r, c + mc]:
                    continue
                step = np.sqrt(2.0)
            else:
                step = 1.0
            nb = nr * cols + nc
            if closed[nb]:
                continue
            new_g = g[node] + step
            if new_g < g[nb]:
                g[nb] = new_g
                parent[nb] = node
                if pos[nb] < 0:
                    dr, dc = abs(nr - goal_row), abs(nc - goal_col)
                    h[nb] = max(dr, dc) + diag_extra * min(dr, dc)
                    f[nb] = new_g + h[nb]
                    seq[nb] = counter
                    counter += 1
                    heap[size] = nb
                    pos[nb] = size
                    size += 1
                    _sift_up(heap, pos, f, h, seq, size - 1)
                else:
                    f[nb] = new_g + h[nb]
                    _sift_up(heap, pos, f, h, seq, pos[nb])
    return parent, np.inf


def astar(grid: GridMap, start_xy, goal_xy, clearance: float = 0.0) -> AStarPath:
    """Shortest 8-connected grid path from the start cell to the goal cell.

    Moves cost 1 (orthogonal) or sqrt(2) (diagonal) times the resolution; the octile
    heuristic is admissible and consistent, so the path is optimal. A diagonal move needs
    both orthogonally adjacent cells free (no corner cutting). Ties are broken by lower
    heuristic, then first insertion, so the result is deterministic.

    Args:
        grid: The map.
        start_xy: World start point [map units].
        goal_xy: World goal point [map units].
        clearance: Obstacles are inflated by this much (see :func:`inflate`) [map units].

    Returns:
        The path; a single cell when start and goal share a cell.

    Raises:
        ValueError: The start or goal is outside the map, in an occupied cell or in the
            inflated zone (the message names which, with the point and its cell).
        NoPathError: The start and goal are not connected at this clearance.
    """
    clearance = _check_clearance(clearance)
    blocked = inflate(grid, clearance)
    start = _locate(grid, blocked, start_xy, "start", clearance)
    goal = _locate(grid, blocked, goal_xy, "goal", clearance)
    parent, cost = _astar_kernel(blocked, _MOVES, start[0], start[1], goal[0], goal[1])
    if not np.isfinite(cost):
        sx, sy = np.asarray(start_xy, dtype=float)
        gx, gy = np.asarray(goal_xy, dtype=float)
        raise NoPathError(
            f"no path from start ({sx:g}, {sy:g}) [cell {start}] to goal ({gx:g}, {gy:g}) "
            f"[cell {goal}] at clearance {clearance:g}"
        )
    cols = grid.shape[1]
    chain = [goal[0] * cols + goal[1]]
    while parent[chain[-1]] >= 0:
        chain.append(int(parent[chain[-1]]))
    flat = np.array(chain[::-1], dtype=np.int64)
    cells = np.column_stack((flat // cols, flat % cols))
    points = grid.cell_centre(cells[:, 0], cells[:, 1])
    for array in (cells, points):
        array.setflags(write=False)
    return AStarPath(cells=cells, points=points, length=float(cost) * grid.resolution)


# -- full pipeline -----------------------------------------------------------------------
def raw_polyline(path: AStarPath, start_xy, goal_xy) -> np.ndarray:
    """The A* path as a polyline from the exact start to the exact goal.

    The first and last cell centres are replaced by the exact points, so the polyline has
    no back-step inside the end cells; it still lies in non-inflated cells (each end point
    is in its end cell, and the next centre is an 8-neighbour reached without cutting a
    corner).
    """
    start = np.asarray(start_xy, dtype=float)
    goal = np.asarray(goal_xy, dtype=float)
    return np.vstack((start, path.points[1:-1], goal))


def plan_path(
    grid: GridMap,
    start_xy,
    goal_xy,
    clearance: float = 0.0,
    config: ChompConfig | None = None,
) -> PlannedPath:
    """A* then CHOMP: a smooth path that keeps the clearance wherever the A* path does.

    Args:
        grid: The map.
        start_xy: World start point [map units].
        goal_xy: World goal point [map units].
        clearance: Required distance to occupied cell centres [map units].
        config: CHOMP parameters; ``None`` = :class:`ChompConfig` defaults.

    Returns:
        The raw and the smoothed path. When start and goal coincide the smooth path is that
        single point.

    Raises:
        ValueError: Bad start / goal (see :func:`astar`).
        NoPathError: No path at this clearance.
    """
    grid_path = astar(grid, start_xy, goal_xy, clearance)
    smooth = chomp(grid, raw_polyline(grid_path, start_xy, goal_xy), clearance, config)
    smooth.setflags(write=False)
    return PlannedPath(astar=grid_path, smooth=smooth)


def plan_reference(
    grid: GridMap,
    start_xy,
    goal_xy,
    clearance: float = 0.0,
    nominal_speed: float = 0.5,
    follower_offsets: np.ndarray | None = None,
    config: ChompConfig | None = None,
    **limits,
) -> tuple[PlannedPath, ReferenceTrajectory]:
    """Plans the leader's path and time-parameterises it.

    Args:
        grid: The map.
        start_xy: World start point [map units].
        goal_xy: World goal point [map units].
        clearance: Required distance to occupied cell centres [map units].
        nominal_speed: Cruise speed [map units / s].
        follower_offsets: ``(N, 2)`` follower offsets in the leader's body frame; the
            reference slows down in turns so that none needs more than ``max_speed``.
        config: CHOMP parameters.
        **limits: ``max_speed``, ``max_yaw_rate``, ``max_accel``, ``yaw_rate_margin`` of
            :func:`~vform_env.trajectory.time_parameterize`.

    Returns:
        ``(path, reference)``.

    Raises:
        ValueError: Bad start / goal, start equal to goal, or bad limits.
        NoPathError: No path at this clearance.
    """
    planned = plan_path(grid, start_xy, goal_xy, clearance, config)
    if len(planned.smooth) < 2:
        raise ValueError("start and goal coincide: there is no path to time-parameterise")
    reference = time_parameterize(
        planned.smooth,
        nominal_speed=nominal_speed,
        follower_offsets=follower_offsets,
        **limits,
    )
    return planned, reference
