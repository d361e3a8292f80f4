"""The team's state and one step's inputs as the arrays the compiled team step reads.

:mod:`controllers.batch` runs the cycle on these: every robot's memory between steps
(:class:`TeamState`, which :class:`controllers.dmpc.RobotController` reads and writes
through its ``plan``, ``plan_age`` and ``hold_point``), the topology packed once per
formation (:class:`TeamLayout`), and each step's per-robot lists packed into flat arrays
with offsets (:func:`pack_inputs`; already packed when :mod:`controllers.infos` read them
stacked, see :mod:`controllers.packed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import chain

import numpy as np

from controllers.bus import MessageBus
from controllers.config import DMPCConfig
from controllers.local import _HESSIAN_MODES
from controllers.packed import LinkAges, Moving, Ragged

__all__ = ["TeamLayout", "TeamState", "pack_inputs", "settings"]


class TeamState:
    """Every robot's memory between steps, in arrays (what the compiled step updates).

    Attributes:
        plan: ``(N, H, 3)`` each robot's plan (valid where ``has_plan``).
        has_plan: ``(N,)`` whether robot ``i`` has a plan.
        plan_age: ``(N,)`` steps since the plan was solved.
        hold_point: ``(N, 3)`` where a holding robot holds (valid where ``holding``).
        holding: ``(N,)`` whether robot ``i`` holds (its parent silent).
    """

    def __init__(self, num_robots: int, horizon: int) -> None:
        self.plan = np.zeros((num_robots, horizon, 3))
        self.has_plan = np.zeros(num_robots, dtype=np.bool_)
        self.plan_age = np.zeros(num_robots, dtype=np.int64)
        self.hold_point = np.zeros((num_robots, 3))
        self.holding = np.zeros(num_robots, dtype=np.bool_)

    def reset(self) -> None:
        self.has_plan[:] = False
        self.plan_age[:] = 0
        self.holding[:] = False

    def arrays(self) -> tuple:
        return self.plan, self.has_plan, self.plan_age, self.hold_point, self.holding


@dataclass(frozen=True, eq=False)
class TeamLayout:
    """The team's topology packed for the kernel, fixed for a formation.

    Attributes:
        groups: ``(G + 1,)`` offsets into ``order``: group 0 is the leader, each other group
            one subtree under it, robots in the per-robot loop's order.
        order: ``(N,)`` the robots, group by group.
        parent: ``(N,)`` each robot's parent (``-1``: the leader).
        parent_link: ``(N,)`` the bus link carrying the parent's messages (``-1``: none).
        track: ``(N,)`` whether the formation term is active.
        offset: ``(N, 2)`` slot in the parent's body frame.
        neighbour_distance: ``(L,)`` desired distance along each bus link (the links of
            robot ``i`` are its neighbours, in order).
    """

    groups: np.ndarray
    order: np.ndarray
    parent: np.ndarray
    parent_link: np.ndarray
    track: np.ndarray
    offset: np.ndarray
    neighbour_distance: np.ndarray

    @classmethod
    def build(cls, robots: list, order: list[int], bus: MessageBus) -> TeamLayout:
        """From the team's :class:`RobotController` list, update order and bus."""
        n = len(robots)
        parent = np.array([r.parent for r in robots], dtype=np.int64)
        root = np.full(n, -1, dtype=np.int64)  # the leader's child each robot descends from
        for i in order:
            p = parent[i]
            root[i] = -1 if p < 0 else (i if parent[p] < 0 else root[p])
        # Subtrees may run in parallel only if no robot reads across them (neighbours are
        # parent and children, so this holds for every V; checked all the same).
        links = [(i, int(j)) for i in range(n) for j in robots[i].neighbours]
        separate = all(parent[i] < 0 or parent[j] < 0 or root[i] == root[j] for i, j in links)
        leaders = [i for i in order if parent[i] < 0]
        if separate:
            subtrees = sorted({int(root[i]) for i in order if root[i] >= 0})
            groups = [leaders] + [[i for i in order if root[i] == r] for r in subtrees]
        else:
            groups = [list(order)]
        parent_link = np.full(n, -1, dtype=np.int64)
        distance = np.zeros(len(bus.link_sender))
        for i, robot in enumerate(robots):
            for k, j in enumerate(robot.neighbours):
                e = int(bus.link_ptr[i]) + k
                distance[e] = robot.neighbour_distance[k]
                if j == robot.parent:
                    parent_link[i] = e
        return cls(
            np.cumsum([0] + [len(g) for g in groups]).astype(np.int64),
            np.array([i for g in groups for i in g], dtype=np.int64),
            parent,
            parent_link,
            np.array([r.track for r in robots], dtype=np.bool_),
            np.array([r.offset for r in robots], dtype=np.float64).reshape(n, 2),
            distance,
        )


def _ragged(rows, width: int, n: int):
    """``(ptr (n + 1,), flat (M, width))`` of per-robot arrays, or ``None`` if one is not
    ``(m, width)`` floats (the per-robot path then handles, or refuses, it)."""
    if len(rows) != n:
        return None
    if isinstance(rows, Ragged):  # already packed (controllers.infos)
        flat = rows.flat
        if flat.ndim != 2 or flat.shape[1] != width or flat.dtype != np.float64:
            return None
        return rows.ptr, flat
    ptr = np.zeros(n + 1, dtype=np.int64)
    try:
        np.cumsum(np.fromiter(map(len, rows), dtype=np.int64, count=n), out=ptr[1:])
        flat = np.concatenate(rows, axis=0) if n else np.zeros((0, width))
    except (TypeError, ValueError):
        return None
    if flat.ndim != 2 or flat.shape[1] != width or len(flat) != ptr[-1]:
        return None
    flat = np.ascontiguousarray(flat, dtype=np.float64)
    return ptr, flat


def _finite(arr: np.ndarray) -> bool:
    return math.isfinite(arr.sum()) or bool(np.isfinite(arr).all())


def pack_inputs(team, poses, obstacles, reference, nearby, ages, moving, fixed):
    """One step's inputs as the kernel's arrays, or ``None`` when anything is unusual
    (non-finite, misshapen, out of range): the per-robot path then runs, and raises what it
    raises, so the two paths can never disagree on odd input."""
    n, H = team.formation.num_robots, team.config.horizon
    try:
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        reference = np.ascontiguousarray(np.asarray(reference, dtype=np.float64)[: H + 1])
    except (TypeError, ValueError):
        return None
    if poses.shape != (n, 3) or reference.shape != (H + 1, 3):
        return None
    if not (_finite(poses) and _finite(reference)):
        return None
    packed = _ragged(obstacles, 2, n)
    if packed is None or not _finite(packed[1]):
        return None
    obs_ptr, obs_cells = packed
    near_ptr = np.zeros(n + 1, dtype=np.int64)
    if nearby is None:
        near_idx = np.zeros(0, dtype=np.int64)
    elif isinstance(nearby, Ragged) and nearby.flat.dtype == np.int64 and nearby.flat.ndim == 1:
        if len(nearby) != n:
            return None
        near_ptr, near_idx = nearby.ptr, nearby.flat
        if len(near_idx) and not 0 <= near_idx.min() <= near_idx.max() < n:
            return None
    else:
        if len(nearby) != n:
            return None
        try:
            np.cumsum(np.fromiter(map(len, nearby), dtype=np.int64, count=n), out=near_ptr[1:])
            near_idx = np.fromiter(chain.from_iterable(nearby), dtype=np.int64)
        except (TypeError, ValueError, OverflowError):
            return None
        if len(near_idx) != near_ptr[-1] or (
            len(near_idx) and not 0 <= near_idx.min() <= near_idx.max() < n
        ):
            return None
    fixed_ptr = np.zeros(n + 1, dtype=np.int64)
    fixed_poses = np.zeros((0, 3))
    if fixed is not None:
        try:
            rows = [np.asarray(f, dtype=np.float64).reshape(-1, 3) for f in fixed]
        except (TypeError, ValueError):
            return None
        if len(fixed) != n or any(len(r) != len(f) for r, f in zip(rows, fixed, strict=True)):
            return None
        fixed_ptr, fixed_poses = _ragged(rows, 3, n)
        if not _finite(fixed_poses):
            return None
    mov_ptr = np.zeros(n + 1, dtype=np.int64)
    mov_pos, mov_vel, mov_rad = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    if isinstance(moving, Moving):
        if len(moving) != n:
            return None
        mov_ptr, mov_pos, mov_vel, mov_rad = (
            moving.ptr,
            moving.position,
            moving.velocity,
            moving.radius,
        )
        if not (_finite(mov_pos) and _finite(mov_vel) and _finite(mov_rad)):
            return None
    elif moving is not None:
        try:
            pos = _ragged([m[0] for m in moving], 2, n)
            vel = _ragged([m[1] for m in moving], 2, n)
            rad = _ragged([np.reshape(m[2], (-1, 1)) for m in moving], 1, n)
        except (TypeError, ValueError, IndexError):
            return None
        if pos is None or vel is None or rad is None:
            return None
        if not (np.array_equal(pos[0], vel[0]) and np.array_equal(pos[0], rad[0])):
            return None
        if not (_finite(pos[1]) and _finite(vel[1]) and _finite(rad[1])):
            return None
        mov_ptr, mov_pos, mov_vel, mov_rad = pos[0], pos[1], vel[1], rad[1][:, 0].copy()
    bus = team.bus
    use_age = ages is not None
    link_age = np.zeros(len(bus.link_sender), dtype=np.int64)
    if isinstance(ages, LinkAges):
        if len(ages) != n:
            return None
        link_age = ages.per_link(bus.link_ptr, bus.link_sender)
    elif use_age:
        if len(ages) != n:
            return None
        senders = bus.link_sender.tolist()
        ptr = bus.link_ptr.tolist()
        try:
            for i, age in enumerate(ages):
                for e in range(ptr[i], ptr[i + 1]):
                    link_age[e] = age.get(senders[e], -1)
        except (AttributeError, TypeError, ValueError, OverflowError):
            return None
    packed = (
        poses,
        reference,
        obs_ptr,
        obs_cells,
        near_ptr,
        near_idx,
        fixed_ptr,
        fixed_poses,
        mov_ptr,
        mov_pos,
        mov_vel,
        mov_rad,
        use_age,
        link_age,
    )
    # The kernel is compiled for writable C arrays: a read-only input (an env's frozen
    # array) would make numba compile it again for that type.
    return tuple(
        a if not isinstance(a, np.ndarray) or a.flags.writeable else a.copy() for a in packed
    )


def settings(config: DMPCConfig) -> tuple:
    """The solver and step settings the kernel reads, in its order."""
    lower, upper = config._bounds_cache
    return (
        lower,
        upper,
        int(config.max_iterations),
        float(config.optimality_tolerance),
        float(config.step_tolerance),
        int(_HESSIAN_MODES[config.hessian]),
        config._packed_parameters,
        float(config.obstacle_filter_radius**2),
        int(config.max_obstacles),
        float(config.robot_radius),
        float(config.moving_margin),
        float(config.dt),
        int(config.silence_timeout),
    )
