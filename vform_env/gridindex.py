"""Obstacle queries on an occupancy grid without a per-cell index: block counts + ring scans.

A :class:`~vform_env.gridmap.GridMap` used to answer nearest-obstacle queries from a KD-tree of
every occupied cell centre. The tree costs ~40 bytes and a few microseconds per occupied cell
to build (a 4000 x 4000 map at 20 % occupancy: 600 MB, 3.9 s), and the env's fixed-radius window
scan reads ``(2 r / resolution)^2`` cells per query: at 0.03 m per cell, 160,000 cells for the
paper's 6-unit filter radius, 1 ms per robot and step. The index here is

* ``bits``: the occupancy packed 8 cells to a byte along each row (``np.packbits``), so one
  byte is one row of an 8 x 8 block and a scan touches occupied cells only;
* ``counts``: occupied cells per 8 x 8 block (int32);
* ``empty``: per block, the chessboard distance in blocks to the nearest non-empty block.

About 0.25 bytes per cell in all. A query visits blocks in square rings around the point's
block, starting at the first ring that can hold an occupied cell (``empty``), skips empty
blocks and blocks whose nearest possible cell cannot improve the answer, and stops at the first
ring that cannot. Its cost grows with the distance to the nearest obstacles, not with the map.

Answers are exact and reproducible:

* :func:`nearest_kernel` ranks cells by ``d2 = (cx - px)**2 + (cy - py)**2``, the arithmetic
  the window scan always used, and breaks ties by the row-major cell index, so cells, order
  and centres are bit for bit those of a row-major scan of the whole window (the tests check
  it against a brute-force reference);
* :func:`clearance_kernel` is the minimum over *every* occupied cell of the signed distance to
  the cell's square, with the arithmetic the KD-tree candidates were scored with.

Each pruning bound is computed with the same monotone float operations as the score it bounds
(or gives up a millionth of a cell where that is not possible), so pruning never drops a cell
that belongs to the answer, ties included.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy.ndimage import distance_transform_cdt

__all__ = ["BLOCK", "block_index", "cells_in_disc", "clearance_kernel", "nearest_kernel"]

BLOCK = 8
"""Cells per block side; 8 so that one byte of ``bits`` is one row of one block."""
# Cell indices are clamped to this before any arithmetic: a point 1e300 units off the map must
# not overflow int64, and no map is anywhere near 2^40 cells across.
_FAR = float(2**40)
# Bounds that cannot use the per-cell arithmetic give up this fraction of a cell: far more than
# the rounding of any coordinate on a map of up to 10^8 cells.
_SLACK = 1e-6
# The position of the lowest set bit of every byte, to walk a byte's occupied cells.
_LOW_BIT = np.array([(b & -b).bit_length() - 1 for b in range(256)], dtype=np.int64)
_LOW_BIT.setflags(write=False)
_POPCOUNT = np.array([bin(b).count("1") for b in range(256)], dtype=np.uint8)
# Up to this many candidates an insertion sort alone is faster than :func:`_sort`'s bucket pass
# (they arrive nearly in order: ~90 of them sort in ~0.9 us by insertion, ~1.3 us by buckets).
_INSERTION_MAX = 96


def block_index(occupancy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(bits, counts, empty)`` of a bool grid (see the module docstring), all read-only."""
    rows = occupancy.shape[0]
    bits = np.packbits(occupancy, axis=1, bitorder="little")
    # Occupied cells per byte by table, so nothing the size of the grid is allocated here.
    per_byte = np.zeros((-(-rows // BLOCK) * BLOCK, bits.shape[1]), dtype=np.uint8)
    per_byte[:rows] = _POPCOUNT[bits]
    counts = per_byte.reshape(-1, BLOCK, bits.shape[1]).sum(axis=1, dtype=np.int32)
    if counts.any():
        empty = distance_transform_cdt(counts == 0, metric="chessboard").astype(np.int32)
    else:  # no occupied cell: GridMap answers every query before reaching a kernel
        empty = np.zeros_like(counts)
    for array in (bits, counts, empty):
        array.setflags(write=False)
    return bits, counts, empty


@numba.njit(cache=True)
def _cell_of(value: float, origin: float, resolution: float) -> int:
    """The cell index holding coordinate ``value``, clamped far outside any map."""
    return math.floor(min(max((value - origin) / resolution, -_FAR), _FAR))


@numba.njit(cache=True)
def _window(rows, cols, row0, col0, reach_cells) -> tuple[int, int, int, int]:
    """The cells ``(r_lo, r_hi, c_lo, c_hi)`` that may lie within ``reach_cells`` of a point in
    cell ``(row0, col0)``: the window the row-major scan always covered, cut to the grid (the
    whole grid for a reach beyond the clamp of :func:`_cell_of`; the distance test decides)."""
    if not reach_cells < _FAR:
        return 0, rows - 1, 0, cols - 1
    reach = math.ceil(reach_cells) + 1
    return (
        max(0, row0 - reach),
        min(rows - 1, row0 + reach),
        max(0, col0 - reach),
        min(cols - 1, col0 + reach),
    )


@numba.njit(cache=True)
def _first_ring(lo_r, hi_r, lo_c, hi_c, pbr, pbc, empty) -> tuple[int, int]:
    """First and last ring around block ``(pbr, pbc)`` that may hold a block of the range."""
    first = max(lo_r - pbr, pbr - hi_r, lo_c - pbc, pbc - hi_c, 0)
    last = max(pbr - lo_r, hi_r - pbr, pbc - lo_c, hi_c - pbc)
    if 0 <= pbr < empty.shape[0] and 0 <= pbc < empty.shape[1]:
        first = max(first, empty[pbr, pbc])  # rings nearer than any non-empty block
    return first, last


@numba.njit(cache=True)
def _byte_mask(bc: int, cs: int, ce: int) -> int:
    """The bits of block column ``bc``'s byte for cell columns ``cs .. ce``."""
    return ((1 << (ce - cs + 1)) - 1) << (cs - bc * BLOCK)


@numba.njit(cache=True)
def _worse(d_a: float, i_a: int, d_b: float, i_b: int) -> bool:
    """Whether cell ``a`` ranks after cell ``b``: farther, or as far and later in row-major."""
    return d_a > d_b or (d_a == d_b and i_a > i_b)


@numba.njit(cache=True)
def _insertion_sort(dist, index, size) -> None:
    """Sorts ``dist[:size], index[:size]`` best first (ties: lower index first) in place."""
    for a in range(1, size):
        d, i = dist[a], index[a]
        b = a
        while b > 0 and _worse(dist[b - 1], index[b - 1], d, i):
            dist[b], index[b] = dist[b - 1], index[b - 1]
            b -= 1
        dist[b], index[b] = d, i


@numba.njit(cache=True)
def _sort(dist, index, size, spare_dist, spare_index, bins) -> None:
    """Sorts ``dist[:size], index[:size]`` best first: a bucket pass, then an insertion pass.

    The buckets split ``[min, max]`` of ``dist`` evenly, two per entry, so after the
    counting pass the entries are nearly in order and the insertion pass, which alone decides
    the order (ties included), moves each only a little. A comparison sort mispredicts a branch
    on every other comparison: for 184 candidates a quickselect cost ~3 us, ``np.argsort``
    ~8 us, this sort ~1.4 us.
    """
    if size < 2:
        return
    if size <= _INSERTION_MAX:
        _insertion_sort(dist, index, size)
        return
    lo, hi = dist[0], dist[0]
    for a in range(1, size):
        lo, hi = min(lo, dist[a]), max(hi, dist[a])
    buckets = min(len(bins) - 1, 2 * size)  # only as many bins as it takes: each is a pass
    # One bucket for all when the range is empty or not finite (a point 1e200 units away has
    # d2 = inf): the insertion pass then sorts alone, and no NaN is ever made an index.
    scale = (buckets - 1) / (hi - lo) if hi > lo else 0.0
    if not math.isfinite(scale):
        scale = 0.0
    bins[: buckets + 1] = 0
    for a in range(size):
        bins[(int((dist[a] - lo) * scale) if scale > 0.0 else 0) + 1] += 1
    for b in range(1, buckets + 1):
        bins[b] += bins[b - 1]
    for a in range(size):
        b = int((dist[a] - lo) * scale) if scale > 0.0 else 0
        spare_dist[bins[b]], spare_index[bins[b]] = dist[a], index[a]
        bins[b] += 1
    for a in range(size):
        d, i = spare_dist[a], spare_index[a]
        b = a
        while b > 0 and _worse(dist[b - 1], index[b - 1], d, i):
            dist[b], index[b] = dist[b - 1], index[b - 1]
            b -= 1
        dist[b], index[b] = d, i


@numba.njit(cache=True)
def _queue_line(line, counts, empty, window, geometry, limit, queue_lb, queue_block, queued):
    """Queues the non-empty blocks of one side of a ring, sorted by their lower bound.

    ``line`` is ``(br, bc, dr, dc, n)``: the ``n`` blocks from ``(br, bc)`` in steps of
    ``(dr, dc)``. An empty block with ``empty = e`` has only empty blocks within ``e - 1`` of
    it, so the walk jumps ``e`` blocks on: along the few-block-wide gaps between racks and
    the open floor of a big map a ring costs a few jumps, not a test of every block.
    Returns the new number of queued blocks.
    """
    br0, bc0, dr, dc, n = line
    r_lo, r_hi, c_lo, c_hi = window
    res, ox, oy, px, py = geometry
    j = 0
    while j < n:
        br, bc = br0 + j * dr, bc0 + j * dc
        if counts[br, bc] == 0:
            j += max(1, empty[br, bc])
            continue
        j += 1
        rs, re = max(r_lo, br * BLOCK), min(r_hi, br * BLOCK + BLOCK - 1)
        cs, ce = max(c_lo, bc * BLOCK), min(c_hi, bc * BLOCK + BLOCK - 1)
        # The block's nearest possible centre, with the per-cell arithmetic: every cell's d2
        # is >= this in floating point too (each operation is monotone).
        xs, xe = ox + (cs + 0.5) * res, ox + (ce + 0.5) * res
        ys, ye = oy + (rs + 0.5) * res, oy + (re + 0.5) * res
        dx = xs - px if px < xs else (px - xe if px > xe else 0.0)
        dy = ys - py if py < ys else (py - ye if py > ye else 0.0)
        lb = dx**2 + dy**2
        if lb > limit:
            continue
        slot = queued
        while slot > 0 and queue_lb[slot - 1] > lb:
            queue_lb[slot], queue_block[slot] = queue_lb[slot - 1], queue_block[slot - 1]
            slot -= 1
        queue_lb[slot], queue_block[slot] = lb, br * counts.shape[1] + bc
        queued += 1
    return queued


@numba.njit(cache=True)
def nearest_one(bits, counts, empty, cols, res, ox, oy, px, py, radius, k, scratch) -> int:
    """The up to ``k`` nearest occupied cells within ``radius`` of ``(px, py)``.

    Leaves their ``d2`` and row-major indices in ``scratch[0]`` and ``scratch[1]``, nearest
    first (ties: lower index first), and returns how many it found. Candidates are appended
    unsorted to a buffer of ``2 k + 64``; when it fills it is sorted and cut to ``k``, which
    tightens the bound. (A sorted insertion shifted ~3,700 entries per query on a 0.03 m map
    with ``k = 60``; a heap cost ~25 ns per accepted cell.)
    """
    best, index, spare_dist, spare_index, bins, queue_lb, queue_block = scratch
    rows = bits.shape[0]
    capacity = best.shape[0]
    if k == 0 or not (math.isfinite(px) and math.isfinite(py)):
        return 0
    row0, col0 = _cell_of(py, oy, res), _cell_of(px, ox, res)
    r_lo, r_hi, c_lo, c_hi = _window(rows, cols, row0, col0, radius / res)
    if r_lo > r_hi or c_lo > c_hi:
        return 0
    r2 = radius * radius
    pbr, pbc = row0 // BLOCK, col0 // BLOCK
    br_lo, br_hi, bc_lo, bc_hi = r_lo // BLOCK, r_hi // BLOCK, c_lo // BLOCK, c_hi // BLOCK
    window, geometry = (r_lo, r_hi, c_lo, c_hi), (res, ox, oy, px, py)
    first, last = _first_ring(br_lo, br_hi, bc_lo, bc_hi, pbr, pbc, empty)
    found = 0
    # The k-th best of the candidates at the last cut: cells ranking after it cannot be in the
    # answer. (Cutting before each ring as well tightens it sooner but costs more than it saves.)
    limit, limit_index = r2, rows * cols
    for ring in range(first, last + 1):
        if ring > 0:
            # Cells in ring j are at least (j - 1) BLOCK + 1/2 cells away along one axis.
            gap = ((ring - 1) * BLOCK + 0.5 - _SLACK) * res
            if gap * gap > limit:
                break
        # The ring's non-empty blocks that may hold a better cell, nearest first: the first
        # cells found are then close to the answer and the bound tightens early. A ring is a
        # row of blocks at its top and bottom and a column at each side, cut to the window.
        queued = 0
        top, bottom = pbr - ring, pbr + ring
        left, right = pbc - ring, pbc + ring
        c0, c1 = max(bc_lo, left), min(bc_hi, right)
        r0, r1 = max(br_lo, top + 1), min(br_hi, bottom - 1)
        lines = (
            (top, c0, 0, 1, c1 - c0 + 1 if top >= br_lo else 0),
            (bottom, c0, 0, 1, c1 - c0 + 1 if bottom <= br_hi and ring > 0 else 0),
            (r0, left, 1, 0, r1 - r0 + 1 if left >= bc_lo else 0),
            (r0, right, 1, 0, r1 - r0 + 1 if right <= bc_hi and ring > 0 else 0),
        )
        for line in lines:
            queued = _queue_line(
                line, counts, empty, window, geometry, limit, queue_lb, queue_block, queued
            )
        for q in range(queued):
            if queue_lb[q] > limit:
                break
            br, bc = queue_block[q] // counts.shape[1], queue_block[q] % counts.shape[1]
            cs, ce = max(c_lo, bc * BLOCK), min(c_hi, bc * BLOCK + BLOCK - 1)
            mask = _byte_mask(bc, cs, ce)
            for row in range(max(r_lo, br * BLOCK), min(r_hi, br * BLOCK + BLOCK - 1) + 1):
                byte = bits[row, bc] & mask
                if byte == 0:
                    continue
                cy = oy + (row + 0.5) * res
                if (cy - py) ** 2 > limit:
                    continue
                while byte:
                    col = bc * BLOCK + _LOW_BIT[byte]
                    byte &= byte - 1
                    cx = ox + (col + 0.5) * res
                    d2 = (cx - px) ** 2 + (cy - py) ** 2
                    flat = row * cols + col
                    if d2 > r2 or _worse(d2, flat, limit, limit_index):
                        continue
                    best[found], index[found] = d2, flat
                    found += 1
                    if found == capacity:
                        _sort(best, index, found, spare_dist, spare_index, bins)
                        found = k
                        limit, limit_index = best[k - 1], index[k - 1]
    _sort(best, index, found, spare_dist, spare_index, bins)
    return min(found, k)


@numba.njit(cache=True)
def nearest_scratch(k, counts) -> tuple:
    """The work arrays of :func:`nearest_one` for up to ``k`` cells (its ``scratch``)."""
    capacity = 2 * k + 64
    ring = 2 * (counts.shape[0] + counts.shape[1]) + 8  # the most blocks a ring can meet
    return (
        np.empty(capacity),  # candidates' d2
        np.empty(capacity, dtype=np.int64),  # candidates' row-major index
        np.empty(capacity),  # the sort's spare arrays and bins
        np.empty(capacity, dtype=np.int64),
        np.empty(2 * capacity + 1, dtype=np.int64),
        np.empty(ring),  # a ring's queued blocks: lower bound, block index
        np.empty(ring, dtype=np.int64),
    )


@numba.njit(cache=True)
def nearest_kernel(bits, counts, empty, cols, res, ox, oy, points, radius, centres, found):
    """Per point, the ``centres.shape[1]`` nearest occupied centres within ``radius``.

    ``radius`` may be ``inf`` (the whole map). Row ``p`` of ``centres`` gets ``found[p]``
    centres, nearest first (ties in row-major order); the rest of the row is left as it was.
    """
    k = centres.shape[1]
    if k == 0:
        found[:] = 0
        return
    scratch = nearest_scratch(k, counts)
    index = scratch[1]
    for p in range(points.shape[0]):
        px, py = points[p, 0], points[p, 1]
        n = nearest_one(bits, counts, empty, cols, res, ox, oy, px, py, radius, k, scratch)
        for s in range(n):
            row, col = index[s] // cols, index[s] % cols
            centres[p, s, 0] = ox + (col + 0.5) * res
            centres[p, s, 1] = oy + (row + 0.5) * res
        found[p] = n


@numba.njit(cache=True)
def cells_in_disc(bits, counts, cols, res, ox, oy, px, py, radius) -> np.ndarray:
    """Row-major indices of the occupied cells whose centre is within ``radius`` (``d2 <= r^2``)."""
    rows = bits.shape[0]
    row0, col0 = _cell_of(py, oy, res), _cell_of(px, ox, res)
    r_lo, r_hi, c_lo, c_hi = _window(rows, cols, row0, col0, radius / res)
    r2 = radius * radius
    hits = []
    for row in range(r_lo, r_hi + 1):
        cy = oy + (row + 0.5) * res
        for bc in range(c_lo // BLOCK, c_hi // BLOCK + 1):
            if c_lo > c_hi or counts[row // BLOCK, bc] == 0:
                continue
            cs, ce = max(c_lo, bc * BLOCK), min(c_hi, bc * BLOCK + BLOCK - 1)
            byte = bits[row, bc] & _byte_mask(bc, cs, ce)
            while byte:
                col = bc * BLOCK + _LOW_BIT[byte]
                byte &= byte - 1
                if (ox + (col + 0.5) * res - px) ** 2 + (cy - py) ** 2 <= r2:
                    hits.append(row * cols + col)
    out = np.empty(len(hits), dtype=np.int64)
    for i in range(len(hits)):
        out[i] = hits[i]
    return out


@numba.njit(cache=True)
def _square_distance(res, ox, oy, row, col, px, py) -> float:
    """Signed distance from ``(px, py)`` to cell ``(row, col)``'s square, < 0 inside it.

    The arithmetic of the former KD-tree candidates: ``|centre - p| - res / 2`` per axis.
    """
    half = 0.5 * res
    dx = abs(ox + (col + 0.5) * res - px) - half
    dy = abs(oy + (row + 0.5) * res - py) - half
    return math.hypot(max(dx, 0.0), max(dy, 0.0)) + min(max(dx, dy), 0.0)


@numba.njit(cache=True)
def clearance_kernel(bits, counts, empty, cols, res, ox, oy, points, out) -> None:
    """Per point, the least signed distance to any occupied cell's square (``inf`` if none)."""
    rows = bits.shape[0]
    br_hi, bc_hi = counts.shape[0] - 1, counts.shape[1] - 1
    half = 0.5 * res
    for p in range(points.shape[0]):
        px, py = points[p, 0], points[p, 1]
        if not (math.isfinite(px) and math.isfinite(py)):
            out[p] = np.nan
            continue
        best = np.inf
        row0, col0 = _cell_of(py, oy, res), _cell_of(px, ox, res)
        pbr, pbc = row0 // BLOCK, col0 // BLOCK
        first, last = _first_ring(0, br_hi, 0, bc_hi, pbr, pbc, empty)
        for ring in range(first, last + 1):
            # Squares in ring j are at least (j - 1) BLOCK cells away along one axis.
            if ring > 1 and ((ring - 1) * BLOCK - _SLACK) * res > best:
                break
            for br in range(max(0, pbr - ring), min(br_hi, pbr + ring) + 1):
                edge_row = br == pbr - ring or br == pbr + ring
                start = max(0, pbc - ring) if edge_row else pbc - ring
                stop = min(bc_hi, pbc + ring) + 1 if edge_row else pbc + ring + 1
                for bc in range(start, stop, 1 if edge_row else 2 * ring):
                    if bc < 0 or bc > bc_hi or counts[br, bc] == 0:
                        continue
                    rs, re = br * BLOCK, min(rows - 1, br * BLOCK + BLOCK - 1)
                    cs, ce = bc * BLOCK, min(cols - 1, bc * BLOCK + BLOCK - 1)
                    # A bound from the block's nearest row and column, scored like a cell; the
                    # slack covers hypot's last-bit rounding.
                    near_c, near_r = min(max(col0, cs), ce), min(max(row0, rs), re)
                    gx = max(abs(ox + (near_c + 0.5) * res - px) - half, 0.0)
                    gy = max(abs(oy + (near_r + 0.5) * res - py) - half, 0.0)
                    if math.hypot(gx, gy) - _SLACK * res > best:
                        continue
                    for row in range(rs, re + 1):
                        byte = bits[row, bc]
                        while byte:
                            col = bc * BLOCK + _LOW_BIT[byte]
                            byte &= byte - 1
                            best = min(best, _square_distance(res, ox, oy, row, col, px, py))
        out[p] = best
