"""Per-robot lists held as flat arrays: what :mod:`controllers.infos` reads and
:mod:`controllers.batch` solves on, without a Python object per robot.

Each container is a sequence with robot ``i``'s entry at ``[i]`` (so the
per-robot loop of :class:`controllers.dmpc.DMPCTeam`, and any caller, indexes it like the
list it replaces) and its arrays under the attributes, robot ``i``'s rows
``ptr[i]:ptr[i + 1]``. Treat the arrays as read-only; they stay writable because the
compiled kernels would be compiled a second time for read-only arrays.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "LinkAges",
    "Moving",
    "Ragged",
    "stacked_ages",
    "stacked_moving",
    "stacked_nearby",
    "stacked_obstacles",
]

_F64, _I64, _BOOL = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_)


def _all_finite(arr: np.ndarray) -> bool:
    # As controllers.infos: one reduction, the exact test only when the sum is not finite.
    return math.isfinite(arr.sum()) or bool(np.isfinite(arr).all())


class Ragged(Sequence):
    """Robot ``i``'s rows ``flat[ptr[i]:ptr[i + 1]]``: an ``(m_i, ...)`` array view, or a
    list of Python ints when ``as_list`` (robot indices).

    Args:
        flat: ``(M, ...)`` every robot's rows, robot by robot.
        counts: ``(N,)`` rows per robot.
        as_list: Index to lists (``flat[...].tolist()``) instead of array views.
    """

    def __init__(self, flat: np.ndarray, counts: np.ndarray, as_list: bool = False) -> None:
        self.flat = np.ascontiguousarray(flat)
        self.ptr = np.concatenate(([0], np.cumsum(counts, dtype=np.int64)))
        if self.ptr[-1] != len(self.flat):
            raise ValueError(f"counts sum to {self.ptr[-1]}, flat has {len(self.flat)} rows")
        self.as_list = as_list

    def __len__(self) -> int:
        return len(self.ptr) - 1

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(len(self))[i]]
        if not -len(self) <= i < len(self):
            raise IndexError(f"robot {i} out of range for {len(self)} robots")
        i = i % len(self)
        rows = self.flat[self.ptr[i] : self.ptr[i + 1]]
        return rows.tolist() if self.as_list else rows


class Moving(Sequence):
    """Robot ``i``'s sensed moving obstacles ``(positions (q, 2), velocities (q, 2), radii
    (q,))``, from flat ``position``, ``velocity``, ``radius`` with offsets ``ptr``."""

    def __init__(
        self, position: np.ndarray, velocity: np.ndarray, radius: np.ndarray, counts: np.ndarray
    ) -> None:
        self.position = np.ascontiguousarray(position, dtype=np.float64)
        self.velocity = np.ascontiguousarray(velocity, dtype=np.float64)
        self.radius = np.ascontiguousarray(radius, dtype=np.float64)
        self.ptr = np.concatenate(([0], np.cumsum(counts, dtype=np.int64)))

    def __len__(self) -> int:
        return len(self.ptr) - 1

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(len(self))[i]]
        if not -len(self) <= i < len(self):
            raise IndexError(f"robot {i} out of range for {len(self)} robots")
        i = i % len(self)
        rows = slice(self.ptr[i], self.ptr[i + 1])
        return self.position[rows], self.velocity[rows], self.radius[rows]


class LinkAges(Sequence):
    """Robot ``i``'s ``{neighbour: age}`` of the latest message its channel delivered from
    each topology neighbour, from padded per-robot slots.

    Args:
        sender: ``(N, K)`` the neighbour in each slot, in the team's indices (``-1``: not a
            robot of the team).
        age: ``(N, K)`` its message's age (``-1``: nothing received yet).
        mask: ``(N, K)`` which slots are real.
    """

    def __init__(self, sender: np.ndarray, age: np.ndarray, mask: np.ndarray) -> None:
        self.sender = np.asarray(sender, dtype=np.int64)
        self.age = np.asarray(age, dtype=np.int64)
        self.mask = np.asarray(mask, dtype=np.bool_) & (self.sender >= 0)

    def __len__(self) -> int:
        return len(self.sender)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(len(self))[i]]
        row = np.flatnonzero(self.mask[i])
        # A dict built slot by slot: a neighbour named twice keeps its last slot's age.
        return dict(zip(self.sender[i, row].tolist(), self.age[i, row].tolist(), strict=True))

    def per_link(self, link_ptr: np.ndarray, link_sender: np.ndarray) -> np.ndarray:
        """``(L,)`` the age along each bus link (receiver ``i``'s links
        ``link_ptr[i]:link_ptr[i + 1]``, from ``link_sender``): ``self[i].get(sender, -1)``."""
        receiver = np.repeat(np.arange(len(link_ptr) - 1), np.diff(link_ptr))
        if self.sender.shape[1] == 0:
            return np.full(len(link_sender), -1, dtype=np.int64)
        match = (self.sender[receiver] == link_sender[:, None]) & self.mask[receiver]
        last = match.shape[1] - 1 - np.argmax(match[:, ::-1], axis=1)
        found = match.any(axis=1)
        return np.where(found, self.age[receiver, last], -1).astype(np.int64)


# --------------------------------------------------------------------------- stacked reading


def _stack(rows: list, key: str):
    """``rows[k][key]`` stacked into one array, or ``None`` when an entry is missing or the
    entries do not stack (different shapes, not arrays)."""
    try:  # np.array, not np.stack: half the time for a thousand small arrays
        stacked = np.array([row[key] for row in rows])
    except (KeyError, TypeError, ValueError):
        return None
    return stacked if stacked.dtype != object else None


def stacked_obstacles(rows: list) -> Ragged | None:
    """Every robot's masked obstacle cells in one pass, when the rows are the env's layout
    (float64 ``(O, 2)`` cells and a bool ``(O,)`` mask, the same ``O`` for all) and every
    masked cell is finite; ``None`` otherwise, and the per-robot pass reads (or refuses)
    them. Either way the same cells in the same order."""
    cells, mask = _stack(rows, "obstacles"), _stack(rows, "obstacle_mask")
    if cells is None or mask is None or cells.dtype != _F64 or mask.dtype != _BOOL:
        return None
    if cells.ndim != 3 or cells.shape[2] != 2 or mask.shape != cells.shape[:2]:
        return None
    valid = cells[mask]
    if valid.size and not _all_finite(valid):
        return None
    return Ragged(valid, mask.sum(axis=1))


def stacked_nearby(rows: list, own: Sequence[int], n: int) -> Ragged | None:
    """Every robot's sensed robot indices in one pass, when the rows are the env's layout
    (int64 ``nearby_index`` and bool ``nearby_mask`` of one length) and every masked index
    is a robot of the team other than the robot itself; ``None`` otherwise (then the
    per-robot pass reads them, or names what is wrong)."""
    index, mask = _stack(rows, "nearby_index"), _stack(rows, "nearby_mask")
    if index is None or mask is None or index.dtype != _I64 or mask.dtype != _BOOL:
        return None
    if index.ndim != 2 or mask.shape != index.shape:
        return None
    seen = index[mask]
    if seen.size:
        itself = index == np.asarray(own, dtype=np.int64)[:, None]
        if seen.min() < 0 or seen.max() >= n or np.any(itself & mask):
            return None
    return Ragged(seen, mask.sum(axis=1), as_list=True)


def stacked_moving(rows: list) -> Moving | bool | None:
    """Every robot's sensed moving obstacles in one pass when the rows are the env's layout
    (float64 positions and velocities ``(P, 2)``, radii ``(P,)``, a bool mask, one ``P``)
    and every sensed entry is finite with a positive radius: a :class:`Moving`, or False
    when no robot senses any; ``None`` otherwise (the per-robot pass reads them, or names
    what is wrong)."""
    mask = _stack(rows, "moving_mask")
    if mask is None or mask.dtype != _BOOL or mask.ndim != 2:
        return None
    if not mask.any():
        return False
    position, velocity = _stack(rows, "moving_position"), _stack(rows, "moving_velocity")
    radius = _stack(rows, "moving_radius")
    if position is None or velocity is None or radius is None:
        return None
    p = mask.shape
    if position.shape != (*p, 2) or velocity.shape != (*p, 2) or radius.shape != p:
        return None
    if not all(a.dtype == _F64 for a in (position, velocity, radius)):
        return None
    position, velocity, radius = position[mask], velocity[mask], radius[mask]
    if not (_all_finite(position) and _all_finite(velocity) and _all_finite(radius)):
        return None
    if np.any(radius <= 0):
        return None
    return Moving(position, velocity, radius, mask.sum(axis=1))


def stacked_ages(rows: list, local: Mapping[int, int]) -> LinkAges | None:
    """Every robot's message ages in one pass, when the rows are the env's layout (integer
    ``neighbour_index`` and ``neighbour_age``, a bool ``neighbour_mask``, one length):
    neighbours mapped to the team's indices by ``local`` (env index -> team index; others
    dropped); ``None`` otherwise (the per-robot pass reads them, or names what is wrong)."""
    index, age = _stack(rows, "neighbour_index"), _stack(rows, "neighbour_age")
    mask = _stack(rows, "neighbour_mask")
    if index is None or age is None or mask is None or mask.dtype != _BOOL:
        return None
    if index.dtype.kind not in "iu" or age.dtype.kind not in "iu" or index.ndim != 2:
        return None
    if not index.shape == age.shape == mask.shape:
        return None
    keys = np.fromiter(local.keys(), dtype=np.int64, count=len(local))
    values = np.fromiter(local.values(), dtype=np.int64, count=len(local))
    table = np.full(int(keys.max(initial=-1)) + 1, -1, dtype=np.int64)
    table[keys[keys >= 0]] = values[keys >= 0]
    known = (index >= 0) & (index < len(table))
    sender = np.where(known, table[np.where(known, index, 0).astype(np.int64)], -1)
    return LinkAges(sender, age, mask)
