"""Nearest-cell queries for points that move a little between queries: a sorted list per point.

The env asks every step, for every robot, for the ``k`` nearest occupied cells within the
obstacle filter radius ``R`` (:func:`vform_env.gridindex.nearest_kernel`). On a big scanned map
that ring scan costs ~3-5 us per robot: it walks the rings of blocks out to ``R`` when few
cells are near, and sorts ~100-200 candidates when a rack's face is near, while the robot
moved about a sixtieth of ``R`` since the last step.

:class:`NearbyCells` keeps, per point, a list of the occupied cells nearest to its *anchor*
``a`` (where it last scanned), sorted by their distance ``e`` to ``a``: the ``capacity``
nearest within ``R + m`` (``m = MARGIN * R``). A query at ``p``, ``delta = |p - a|`` away,
walks the list in that order, keeping the ``k`` best by their distance to ``p``, and stops at
the first cell with ``e - delta`` beyond the ``k``-th best (or beyond ``R``): by the
triangle inequality no later cell, and no cell left off the list (all at ``e >=`` the
list's last), can be nearer. The list is *complete* when it holds every cell within
``R + m``; then any ``p`` with ``delta <= m`` is answered from it. A *full* list (``capacity``
cells, more beyond) answers ``p`` when the walk stops early or its last cell's
``e - delta`` is beyond the answer's bound. Otherwise the point scans again from ``p`` and
``p`` becomes its anchor; a robot near a rack re-anchors every few steps, one on open floor
every ``m / (v_max dt)`` steps. On ``benchmarks/planning.py``'s warehouse round (robots on
random commands, ~28 cells seen each, half of them near more than ``capacity``) a query
costs 1.4 us instead of the ring scan's 3.3, with 2.4 % of the queries scanning again.

Answers are bit for bit those of :meth:`GridMap.nearest_cells_into`: the same ``d2``
arithmetic, the same inclusion ``d2 <= R^2``, the same order (ties: row-major index). Each
bound gives up a billionth of the distance and of a cell: far more than the rounding of the
``d2`` and distance arithmetic.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from vform_env.gridindex import nearest_one, nearest_scratch
from vform_env.gridmap import GridMap

__all__ = ["MARGIN", "MAX_BYTES", "NearbyCells"]

MARGIN = 0.1
"""The anchor margin ``m`` as a fraction of the radius: a robot at ``v_max`` re-anchors about
every sixth step on the paper's scale, and a complete list covers 21 % more area than the
disc it answers for."""
MAX_BYTES = 64 * 2**20
"""The most memory one :class:`NearbyCells` gives its lists [bytes]."""
_STALE = -1  # ``state[p, 2]`` when the point has no list: scan at the next query
_EPS = 1e-9


@numba.njit(cache=True)
def _reach(d2: float, res: float) -> float:
    """A distance surely beyond ``sqrt(d2)``: a cell known to be farther is not a candidate."""
    return math.sqrt(d2) * (1.0 + _EPS) + _EPS * res


@numba.njit(cache=True)
def _walk(px, py, delta, order, table, held, full, tail, res, r2, k, best, index):
    """The ``k`` best cells of one point's list (module docstring) into ``best``/``index``,
    sorted; returns how many, or -1 when the list cannot vouch for the answer."""
    found = 0
    # A listed cell at ``spread > stop`` is more than sqrt(limit) from the point.
    stop = _reach(r2, res) + delta
    for j in range(held):
        if table[j, 0] > stop:
            return found  # no later cell, and none off the list, can be nearer
        flat = order[j]
        d2 = (table[j, 1] - px) ** 2 + (table[j, 2] - py) ** 2
        if d2 > r2:
            continue
        if found == k:
            if d2 > best[k - 1] or (d2 == best[k - 1] and flat > index[k - 1]):
                continue
            found -= 1  # the k-th makes room
        slot = found
        # Nearly in order already (the anchor is near): the insertion moves a cell a little.
        while slot > 0 and (
            best[slot - 1] > d2 or (best[slot - 1] == d2 and index[slot - 1] > flat)
        ):
            best[slot], index[slot] = best[slot - 1], index[slot - 1]
            slot -= 1
        best[slot], index[slot] = d2, flat
        found += 1
        if found == k:
            stop = _reach(best[k - 1], res) + delta
    if full and not tail > stop:
        return -1  # a cell off the list may be nearer
    return found


@numba.njit(cache=True)
def _rescan(bits, counts, empty, cols, res, ox, oy, px, py, reach, state, order, table) -> None:
    """One point's list from a ring scan at ``(px, py)``, its new anchor: the ``capacity``
    nearest cells within ``reach``, sorted, with their distances and centres (the centres
    with the ring scan's arithmetic: the same bits)."""
    capacity = order.shape[0]
    scratch = nearest_scratch(capacity, counts)
    held = nearest_one(bits, counts, empty, cols, res, ox, oy, px, py, reach, capacity, scratch)
    for j in range(held):
        flat = scratch[1][j]
        order[j] = flat
        table[j, 0] = math.sqrt(scratch[0][j])
        table[j, 1] = ox + (flat % cols + 0.5) * res
        table[j, 2] = oy + (flat // cols + 0.5) * res
    state[0], state[1], state[2] = px, py, held
    state[3] = table[held - 1, 0] if held == capacity else -1.0


@numba.njit(cache=True)
def _list_kernel(
    bits,
    counts,
    empty,
    cols,
    res,
    ox,
    oy,
    points,
    radius,
    margin,
    centres,
    found,
    state,
    order,
    table,
):
    """:func:`vform_env.gridindex.nearest_kernel` through the per-point lists.

    ``state`` is ``(P, 4)``: anchor x, y, the list's length (``_STALE``: none), and its last
    cell's distance to the anchor when the list is full (``-1`` when complete); ``order``
    ``(P, capacity)`` the listed cells' row-major indices, nearest first, and ``table``
    ``(P, capacity, 3)`` their distances to the anchor and their centres.
    """
    k = centres.shape[1]
    if k == 0:
        found[:] = 0
        return
    best, index = np.empty(k), np.empty(k, dtype=np.int64)
    r2 = radius * radius
    # Every cell within ``radius`` of a point within ``margin`` of the anchor is within this.
    reach = (radius + margin) * (1.0 + _EPS) + _EPS * res
    for p in range(points.shape[0]):
        px, py = points[p, 0], points[p, 1]
        if not (math.isfinite(px) and math.isfinite(py)):
            found[p] = 0
            state[p, 2] = _STALE
            continue
        n = -1
        for attempt in range(2):
            delta = math.hypot(px - state[p, 0], py - state[p, 1])
            stale = state[p, 2] == _STALE or (state[p, 3] < 0.0 and delta > margin)
            if attempt == 1 or stale:
                _rescan(
                    bits,
                    counts,
                    empty,
                    cols,
                    res,
                    ox,
                    oy,
                    px,
                    py,
                    reach,
                    state[p],
                    order[p],
                    table[p],
                )
                delta = 0.0
            held, full, tail = int(state[p, 2]), state[p, 3] >= 0.0, state[p, 3]
            n = _walk(px, py, delta, order[p], table[p], held, full, tail, res, r2, k, best, index)
            if n >= 0 or stale:
                break
        if n < 0:  # a full list scanned from here still cannot vouch (ties at its end)
            scratch = nearest_scratch(k, counts)
            n = nearest_one(bits, counts, empty, cols, res, ox, oy, px, py, radius, k, scratch)
            best[:n], index[:n] = scratch[0][:n], scratch[1][:n]
        for s in range(n):
            row, col = index[s] // cols, index[s] % cols
            centres[p, s, 0] = ox + (col + 0.5) * res
            centres[p, s, 1] = oy + (row + 0.5) * res
        found[p] = n


class NearbyCells:
    """The nearest occupied cells within ``radius`` of a fixed number of moving points.

    Args:
        grid: The map (the lists describe it only).
        num_points: ``P``, the points asked about at each query (one per robot).
        radius: Search radius [map units], finite and > 0.
        capacity: Most cells listed per point (more than the ``k`` asked for), cut so that the
            lists take at most :data:`MAX_BYTES` (32 bytes per listed cell): a vector env of
            thousands of envs of many robots gets shorter lists, or none that can answer
            (``k >= capacity``: every query then scans the rings, as without lists).

    Attributes:
        capacity: The cells listed per point.
    """

    def __init__(self, grid: GridMap, num_points: int, radius: float, capacity: int = 256):
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"NearbyCells: radius must be finite and > 0, got {radius!r}")
        self.grid, self.radius = grid, float(radius)
        self.margin = MARGIN * self.radius
        self.capacity = max(1, min(int(capacity), MAX_BYTES // (32 * max(1, num_points))))
        self._state = np.empty((num_points, 4))
        self._order = np.zeros((num_points, self.capacity), dtype=np.int64)
        self._table = np.zeros((num_points, self.capacity, 3))
        self.reset()

    def __len__(self) -> int:
        """``P``, the points it answers for."""
        return len(self._state)

    def reset(self) -> None:
        """Forgets every list (after a reset the points may be anywhere)."""
        self._state[:] = np.inf
        self._state[:, 2] = _STALE

    def query(self, points: np.ndarray, centres: np.ndarray, counts: np.ndarray) -> None:
        """:meth:`GridMap.nearest_cells_into` for the ``P`` points (same answers).

        Args:
            points: ``(P, 2)`` float64, point ``p`` the same point as at the last query.
            centres: ``(P, k, 2)`` float64 output, nearest first; the rest left as it was.
            counts: ``(P,)`` int64 output.
        """
        if len(points) != len(self._state):  # the kernel indexes its lists by row, unchecked
            raise ValueError(f"NearbyCells: {len(self._state)} points, got {len(points)}")
        if centres.shape[1] >= self.capacity:
            self.grid.nearest_cells_into(points, self.radius, centres, counts)
            return
        _list_kernel(
            *self.grid.kernel_args(),
            points,
            self.radius,
            self.margin,
            centres,
            counts,
            self._state,
            self._order,
            self._table,
        )
