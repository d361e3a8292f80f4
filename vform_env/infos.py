"""The env's infos: numbers only, one fixed shape and dtype per key, the same for every agent.

Any client can stack them (over agents, envs or time) because nothing in them depends on
the agent or the step: variable-length lists (neighbours, nearby robots, obstacle cells) are
padded to a size fixed at construction and come with a mask, other robots are named by
their index in ``env.possible_agents``, and the reward's terms are flat ``reward_<term>``
scalars. The layout is the table in :mod:`vform_env.env` (:data:`INFO_KEYS` here, per env:
:attr:`InfoBuilder.layout`).

A client may keep and stack what it got, and nothing it does to it reaches the env or
another step's infos. Every array handed out is one of two kinds:

* **per step** (:data:`STEP_KEYS`): new at every step and writable, rows of one fresh
  ``(N, ...)`` array per key (one allocation per key and step, not per agent);
* **constant** (:data:`CONSTANT_KEYS`, ``reference``, ``reference_velocity``): read-only,
  built once and never written again, so the same array may be handed out at every step
  and to every agent. The V's own keys are the rows of tables built for the lineup (a
  failure builds new ones and leaves the old as they were); the reference keys are
  read-only views of the env's reference tables. Writing into one raises ``ValueError``
  (``assignment destination is read-only``); ``.copy()`` gives a writable one. An info
  builder is never copied (a deep copy of an env shares its builders, whose arrays stay
  read-only).

Scalars are numpy scalars (``np.int64`` / ``np.float64``), immutable: ``time`` is one
scalar for every agent.
"""

from __future__ import annotations

import numba
import numpy as np

from vform_env.agents import AgentTopology, Lineup
from vform_env.rewards import REWARD_TERMS, TERM_NAMES

__all__ = [
    "CONSTANT_KEYS",
    "INFO_KEYS",
    "REWARD_KEYS",
    "SHARED_KEYS",
    "STEP_KEYS",
    "InfoBuilder",
    "fill_nearby",
    "fill_nearby_pairs",
    "info_keys",
    "sense_moving",
]

# The info key of each reward term, in TERM_NAMES order (the paper reward's; an env's own are
# InfoBuilder.reward_keys, those of its reward).
REWARD_KEYS = tuple(f"reward_{name}" for name in TERM_NAMES)
# The keys that come before and after the reward's.
_BEFORE_REWARD = (
    "agent_index",
    "pose",
    "measurement_age",
    "parent",
    "layer",
    "offset",
    "formation_offset",
    "neighbour_index",
    "neighbour_mask",
    "neighbour_poses",
    "neighbour_age",
    "nearby_index",
    "nearby_mask",
    "nearby_poses",
    "obstacles",
    "obstacle_mask",
    "moving_position",
    "moving_velocity",
    "moving_radius",
    "moving_mask",
    "reference",
    "reference_velocity",
    "time",
)
_AFTER_REWARD = ("collisions", "collisions_total", "action_clipped", "clipped_actions")


def info_keys(terms: tuple[str, ...] = TERM_NAMES) -> tuple[str, ...]:
    """Every key, in the order an agent's info dict lists them, of an env whose reward has
    the terms ``terms`` (one ``reward_<term>`` key each, in their order)."""
    return (*_BEFORE_REWARD, *(f"reward_{name}" for name in terms), *_AFTER_REWARD)


# Every key of an env with the paper reward (VFormation-v1's), in the order an agent's info
# dict lists them. Shapes use N (robots), M (neighbour slots), K (nearby slots), O
# (max_obstacles), P (max_moving) and H (reference_horizon).
INFO_KEYS = info_keys(TERM_NAMES)

# The keys fixed by the lineup (who follows whom): built once per lineup, read-only.
CONSTANT_KEYS = (
    "agent_index",
    "parent",
    "layer",
    "offset",
    "formation_offset",
    "neighbour_index",
    "neighbour_mask",
)
# The keys every agent of a step gets the same object of: read-only views of the reference
# tables and the one ``time`` scalar.
SHARED_KEYS = ("reference", "reference_velocity", "time")
# The keys the parallel env allocates afresh at every step: all the others.
STEP_KEYS = tuple(key for key in INFO_KEYS if key not in CONSTANT_KEYS + SHARED_KEYS)


@numba.njit(cache=True)
def _nearby_insert(i, j, d, found, k, distance, nearby_index):
    """Robot ``j`` at distance ``d`` into robot ``i``'s sorted list of ``found`` (at most
    ``k``): a tie keeps the robot already there, the lower index (``j`` come in increasing
    order). Returns the new count."""
    # A tie with the K-th keeps the robot already there (the lower index).
    if found == k and d >= distance[k - 1]:
        return found
    slot = min(found, k - 1)
    while slot > 0 and distance[slot - 1] > d:
        distance[slot] = distance[slot - 1]
        nearby_index[i, slot] = nearby_index[i, slot - 1]
        slot -= 1
    distance[slot] = d
    nearby_index[i, slot] = j
    return min(found + 1, k)


@numba.njit(cache=True)
def _nearby_finish(i, found, k, measured, nearby_index, nearby_mask, nearby_poses):
    for s in range(k):
        if s < found:
            j = nearby_index[i, s]
            nearby_mask[i, s] = True
            for c in range(3):
                nearby_poses[i, s, c] = measured[j, c]
        else:
            nearby_index[i, s] = -1
            nearby_mask[i, s] = False
            for c in range(3):
                nearby_poses[i, s, c] = 0.0


@numba.njit(cache=True)
def fill_nearby_pairs(measured, visible, radius, nearby_index, nearby_mask, nearby_poses):
    """:func:`fill_nearby` by testing every pair: ``O(N^2)``, the reference the cell search
    must equal entry for entry."""
    n = measured.shape[0]
    k = nearby_index.shape[1]
    distance = np.empty(max(k, 1))
    for i in range(n):
        found = 0
        for j in range(n):
            if j == i or k == 0 or not visible[j]:
                continue
            d = np.hypot(measured[j, 0] - measured[i, 0], measured[j, 1] - measured[i, 1])
            if d <= radius:
                found = _nearby_insert(i, j, d, found, k, distance, nearby_index)
        _nearby_finish(i, found, k, measured, nearby_index, nearby_mask, nearby_poses)


# Below this many robots every pair is tested: the cells cost more than they save.
NEARBY_CELLS_FROM = 64


@numba.njit(cache=True)
def fill_nearby(
    measured: np.ndarray,
    visible: np.ndarray,
    radius: float,
    nearby_index: np.ndarray,
    nearby_mask: np.ndarray,
    nearby_poses: np.ndarray,
) -> None:
    """The robots every robot's range sensor sees. From :data:`NEARBY_CELLS_FROM` robots
    on, each robot tests only the robots in its cell and the 8 around it, of square cells a
    little wider than ``radius`` (every robot within ``radius`` is in one of them; the
    occupied cells sorted, found by binary search), so a step costs ``O(N log N)`` rather
    than ``O(N^2)``; the candidates are tested in increasing index order, so the result is
    :func:`fill_nearby_pairs`'s entry for entry.

    Args:
        measured: ``(N, 3)`` measured poses.
        visible: ``(N,)`` bool, the robots there are to see (a removed one is not).
        radius: Sensing radius [map units].
        nearby_index: ``(N, K)`` output: the other robots within ``radius``, nearest first
            (ties by index), at most K of them (the K nearest); ``-1`` after the last.
        nearby_mask: ``(N, K)`` output: ``True`` where ``nearby_index`` holds a robot.
        nearby_poses: ``(N, K, 3)`` output: their measured poses, zeros after the last.
    """
    n = measured.shape[0]
    k = nearby_index.shape[1]
    if n < NEARBY_CELLS_FROM or k == 0 or not (0.0 < radius < np.inf):
        fill_nearby_pairs(measured, visible, radius, nearby_index, nearby_mask, nearby_poses)
        return
    members = np.flatnonzero(visible)
    if members.size == 0:
        fill_nearby_pairs(measured, visible, radius, nearby_index, nearby_mask, nearby_poses)
        return
    # Cells wider than the radius by far more than rounding: a robot within it is at most
    # one cell away in x and in y.
    side = radius * (1.0 + 1e-6)
    x0 = measured[members, 0].min()
    y0 = measured[members, 1].min()
    nx = int((measured[members, 0].max() - x0) / side) + 1
    ny = int((measured[members, 1].max() - y0) / side) + 1
    if nx > 2**30 or ny > 2**30:  # cell keys would overflow: a spread no map holds
        fill_nearby_pairs(measured, visible, radius, nearby_index, nearby_mask, nearby_poses)
        return
    cell = np.empty(members.size, np.int64)
    for m in range(members.size):
        j = members[m]
        cx = int((measured[j, 0] - x0) / side)
        cy = int((measured[j, 1] - y0) / side)
        cell[m] = cx * ny + cy
    # The occupied cells only, sorted (a V is a thin line across a wide square): each
    # neighbour cell's robots are found by binary search.
    order = np.argsort(cell, kind="mergesort")  # stable: each cell's robots by index
    keys = cell[order]
    sorted_members = members[order]
    candidates = np.empty(members.size, np.int64)
    distance = np.empty(k)
    for i in range(n):
        cx = int(np.floor((measured[i, 0] - x0) / side))
        cy = int(np.floor((measured[i, 1] - y0) / side))
        count = 0
        for ax in range(max(cx - 1, 0), min(cx + 1, nx - 1) + 1):
            for ay in range(max(cy - 1, 0), min(cy + 1, ny - 1) + 1):
                c = ax * ny + ay
                lo = np.searchsorted(keys, c, side="left")
                hi = np.searchsorted(keys, c, side="right")
                for m in range(lo, hi):
                    j = sorted_members[m]
                    if j != i:
                        candidates[count] = j
                        count += 1
        chosen = np.sort(candidates[:count])
        found = 0
        for m in range(count):
            j = chosen[m]
            d = np.hypot(measured[j, 0] - measured[i, 0], measured[j, 1] - measured[i, 1])
            if d <= radius:
                found = _nearby_insert(i, j, d, found, k, distance, nearby_index)
        _nearby_finish(i, found, k, measured, nearby_index, nearby_mask, nearby_poses)


@numba.njit(cache=True)
def sense_moving(
    measured: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    radius: np.ndarray,
    sensing_radius: float,
    out_position: np.ndarray,
    out_velocity: np.ndarray,
    out_radius: np.ndarray,
    out_mask: np.ndarray,
) -> None:
    """The moving obstacles every robot senses: those whose disc comes within
    ``sensing_radius`` of its measured position, nearest disc first (ties by index), at
    most ``P`` of them; zeros and mask ``False`` after the last.

    Args:
        measured: ``(N, 3)`` measured poses.
        positions, velocities: ``(Q, 2)`` every obstacle's centre and velocity.
        radius: ``(Q,)`` their radii.
        sensing_radius: [map units].
        out_position, out_velocity: ``(N, P, 2)`` outputs.
        out_radius: ``(N, P)`` output.
        out_mask: ``(N, P)`` bool output.
    """
    n, p = out_mask.shape
    gap = np.empty(max(p, 1))
    which = np.empty(max(p, 1), dtype=np.int64)
    for i in range(n):
        found = 0
        for q in range(positions.shape[0] if p > 0 else 0):
            d = np.hypot(positions[q, 0] - measured[i, 0], positions[q, 1] - measured[i, 1])
            g = d - radius[q]
            if g > sensing_radius or (found == p and g >= gap[p - 1]):
                continue
            slot = min(found, p - 1)
            while slot > 0 and gap[slot - 1] > g:
                gap[slot] = gap[slot - 1]
                which[slot] = which[slot - 1]
                slot -= 1
            gap[slot] = g
            which[slot] = q
            found = min(found + 1, p)
        for s in range(p):
            ok = s < found
            q = which[s] if ok else 0
            out_mask[i, s] = ok
            out_radius[i, s] = radius[q] if ok else 0.0
            for c in range(2):
                out_position[i, s, c] = positions[q, c] if ok else 0.0
                out_velocity[i, s, c] = velocities[q, c] if ok else 0.0


def _read_only(array: np.ndarray, dtype: type) -> np.ndarray:
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out


class InfoBuilder:
    """Builds every agent's infos each step, in the fixed layout of :attr:`keys`
    (:func:`info_keys` of the reward's terms: :data:`INFO_KEYS` for the paper reward).

    Built once per lineup; holds only read-only tables, so a deep copy is the builder
    itself (:meth:`__deepcopy__`: copies of an env share it), and
    fills arrays its caller owns: :meth:`allocate_step` makes the parallel env's fresh
    per-step arrays at every step, :meth:`allocate` the vector env's batch arrays of every
    key once.

    Args:
        topology: The agents' topology tables.
        lineup: Who follows whom (slots, offsets to parents, layers, parents).
        max_nearby: Nearby slots K.
        max_obstacles: Obstacle slots O.
        max_moving: Moving-obstacle slots P.
        horizon: Reference rows are ``H + 1``.
        reward_terms: The reward's terms (:data:`vform_env.rewards.REWARD_TERMS`).
    """

    def __init__(
        self,
        topology: AgentTopology,
        lineup: Lineup,
        max_nearby: int,
        max_obstacles: int,
        max_moving: int,
        horizon: int,
        reward_terms: tuple[str, ...] = TERM_NAMES,
    ) -> None:
        if tuple(reward_terms) not in REWARD_TERMS.values():
            raise ValueError(f"unknown reward terms {reward_terms!r}")
        #: Every key, in the order an agent's info dict lists them.
        self.keys = keys = info_keys(tuple(reward_terms))
        #: The reward's ``reward_<term>`` keys, in its terms' order.
        self.reward_keys = tuple(f"reward_{name}" for name in reward_terms)
        #: The keys allocated afresh at every step (:data:`STEP_KEYS` of this reward).
        self.step_keys = tuple(k for k in keys if k not in CONSTANT_KEYS + SHARED_KEYS)
        n, m = topology.slot_owner.shape
        self.max_nearby, self.max_obstacles, self.max_moving = max_nearby, max_obstacles, max_moving
        self._slots = _read_only(np.arange(max_obstacles), np.int64)
        #: ``{key: (N, ...) read-only array}`` of :data:`CONSTANT_KEYS`, this lineup's.
        self.constants = {
            "agent_index": _read_only(np.arange(n), np.int64),
            "parent": _read_only(lineup.parent, np.int64),
            "layer": _read_only(lineup.layer, np.int64),
            "offset": _read_only(lineup.relative, np.float64),
            "formation_offset": _read_only(lineup.offsets, np.float64),
            "neighbour_index": _read_only(topology.slot_owner, np.int64),
            "neighbour_mask": _read_only(topology.slot_owner >= 0, np.bool_),
        }
        # Every key's column in the keys' order. The constants' are made here, once (numpy
        # scalars, immutable, and read-only rows: a step builds no object for them); the
        # others are put in at each step (:meth:`dicts`), at these positions.
        self._columns = tuple(
            tuple(self.constants[key]) if key in CONSTANT_KEYS else () for key in keys
        )
        self._step_positions = tuple((keys.index(key), key) for key in self.step_keys)
        self._shared_positions = tuple(keys.index(key) for key in SHARED_KEYS)
        h = horizon + 1
        f8, i8, b1 = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_)
        shapes = {
            "agent_index": ((), i8),
            "pose": ((3,), f8),
            "measurement_age": ((), i8),
            "parent": ((), i8),
            "layer": ((), i8),
            "offset": ((2,), f8),
            "formation_offset": ((2,), f8),
            "neighbour_index": ((m,), i8),
            "neighbour_mask": ((m,), b1),
            "neighbour_poses": ((m, 3), f8),
            "neighbour_age": ((m,), i8),
            "nearby_index": ((max_nearby,), i8),
            "nearby_mask": ((max_nearby,), b1),
            "nearby_poses": ((max_nearby, 3), f8),
            "obstacles": ((max_obstacles, 2), f8),
            "obstacle_mask": ((max_obstacles,), b1),
            "moving_position": ((max_moving, 2), f8),
            "moving_velocity": ((max_moving, 2), f8),
            "moving_radius": ((max_moving,), f8),
            "moving_mask": ((max_moving,), b1),
            "reference": ((h, 3), f8),
            "reference_velocity": ((h, 3), f8),
            "time": ((), f8),
            **{key: ((), f8) for key in self.reward_keys},
            "collisions": ((), i8),
            "collisions_total": ((), i8),
            "action_clipped": ((), i8),
            "clipped_actions": ((), i8),
        }
        #: ``{key: (shape, dtype)}`` of every agent's infos, in :attr:`keys` order.
        self.layout = {key: shapes[key] for key in keys}
        self._n = n
        # (key, (N, ...), dtype) of every per-step array, made up once: building the shapes
        # and reading the layout at each step doubled the cost of allocating them.
        self._step_arrays = tuple(
            (key, (n, *shapes[key][0]), shapes[key][1]) for key in self.step_keys
        )

    def __deepcopy__(self, memo: dict) -> InfoBuilder:
        # Immutable: a copy would only turn the read-only arrays it hands out into writable
        # ones (numpy's deepcopy), which every later step would share.
        return self

    def allocate(self, batch: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
        """Fresh ``batch + (N,) + shape`` arrays for every key of :attr:`layout`, uninitialised
        (:meth:`fill` and the sensing step write every element of them)."""
        return {
            key: np.empty((*batch, self._n, *shape), dtype=dtype)
            for key, (shape, dtype) in self.layout.items()
        }

    def allocate_step(self) -> dict[str, np.ndarray]:
        """Fresh ``(N,) + shape`` arrays of the :attr:`step_keys` only, uninitialised: what
        the parallel env hands out afresh at a step (:meth:`dicts` adds the others)."""
        return {key: np.empty(shape, dtype) for key, shape, dtype in self._step_arrays}

    def fill(
        self,
        out: dict[str, np.ndarray],
        reference: np.ndarray,
        reference_velocity: np.ndarray,
        time: float,
        measurement_age: np.ndarray,
        terms: np.ndarray,
        new_collisions: np.ndarray,
        collisions_total: np.ndarray,
        was_clipped: np.ndarray,
        clipped_total: np.ndarray,
    ) -> None:
        """Writes the keys of ``out`` (``(N, ...)`` arrays: :meth:`allocate`'s, every key, or
        :meth:`allocate_step`'s, the per-step ones) that are not sensed: the sensing step
        (:meth:`vform_env.perception.Perception._sense`) writes ``pose``,
        ``neighbour_poses``, ``neighbour_age``, the three ``nearby_*`` keys
        (:func:`fill_nearby`), ``obstacles``, ``obstacle_mask`` (:meth:`obstacle_mask`) and
        the four ``moving_*`` keys, from which it also builds the observations and the
        reward; this writes every other key ``out`` has.

        Args:
            out: Every key's ``(N, ...)`` array, or the per-step keys' only.
            reference: ``(H + 1, 3)`` the leader's reference from now on.
            reference_velocity: ``(H + 1, 3)`` its body-frame velocity.
            time: Env time [s].
            measurement_age: ``(N,)`` steps since each robot's last fresh pose measurement.
            terms: ``(N, len(reward_keys))`` the reward's terms.
            new_collisions: ``(N,)`` contacts begun this step.
            collisions_total: ``(N,)`` contacts so far.
            was_clipped: ``(N,)`` bool, whether the action was clipped this step.
            clipped_total: ``(N,)`` clipped actions so far.
        """
        if len(out) == len(self.layout):  # every key (the vector env's): the constants too
            for key, value in self.constants.items():
                out[key][:] = value
            # Every agent gets the leader's reference: one broadcasting assignment per key.
            out["reference"][:] = reference
            out["reference_velocity"][:] = reference_velocity
            out["time"][:] = time
        out["measurement_age"][:] = measurement_age
        for t, key in enumerate(self.reward_keys):
            out[key][:] = terms[:, t]
        out["collisions"][:] = new_collisions
        out["collisions_total"][:] = collisions_total
        out["action_clipped"][:] = was_clipped
        out["clipped_actions"][:] = clipped_total

    def obstacle_mask(self, cell_counts: np.ndarray, out: np.ndarray) -> None:
        """``out`` ``(N, O)``: slot ``s`` holds a cell where ``s < cell_counts`` (a count above O
        leaves every slot filled)."""
        np.less(self._slots, cell_counts[:, None], out=out)

    def dicts(
        self,
        names: list[str],
        out: dict[str, np.ndarray],
        reference: np.ndarray,
        reference_velocity: np.ndarray,
        time: float,
    ) -> dict[str, dict]:
        """``{name: info}`` for every robot, ``names[i]`` being robot ``i``: row ``i`` of every
        per-step key's array in ``out`` (:meth:`allocate_step`'s; a view of it, or a numpy
        scalar), this lineup's constants, and ``reference`` / ``reference_velocity``
        (read-only ``(H + 1, 3)``, the same arrays for every agent) and ``time``."""
        n = self._n
        columns = list(self._columns)
        for position, key in self._step_positions:
            columns[position] = out[key]
        reference_at, velocity_at, time_at = self._shared_positions
        columns[reference_at] = (reference,) * n
        columns[velocity_at] = (reference_velocity,) * n
        columns[time_at] = (np.float64(time),) * n
        # Not strict: every column has N rows by construction, and strict zips cost half
        # the time of this loop.
        return {
            name: dict(zip(self.keys, values, strict=False))
            for name, values in zip(names, zip(*columns, strict=False), strict=False)
        }
