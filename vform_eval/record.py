"""One episode as plain arrays, and its score: :class:`EpisodeRecord`.

This module owns the episode's data and the ``run.npz`` format. A record is what
``run.npz`` stores, checked when it is built (:class:`RunFormatError`), and
:meth:`EpisodeRecord.metrics` scores it with the formulas of :mod:`vform_eval.metrics`:
every number of ``metrics.json`` is a function of the record alone, so ``vform report``
recomputes it from the file. Records are made by :func:`vform_eval.rollout.record_episode`
and read back by :func:`vform_eval.run_folder.load_run`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from vform_env.gridmap import GridMap
from vform_eval.metrics import (
    finite_or_none,
    goal_reached_step,
    heading_error_deg,
    position_error,
    solver_metrics,
    summary,
)

__all__ = ["EpisodeRecord", "RunFormatError"]


class RunFormatError(ValueError):
    """A record (or the ``run.npz`` it was read from) that is not a valid episode: the
    message names the file, where known, and what is wrong."""


def _array(name: str, value: Any, shape: tuple[int, ...], kind: str = "real") -> np.ndarray:
    """``value`` as an array of ``shape`` (``-1``: any length) and ``kind`` (``real``:
    integer or float, ``int``: integer or bool)."""
    array = np.asarray(value)
    allowed = "biu" if kind == "int" else "biuf"
    if array.dtype.kind not in allowed:
        what = "integers" if kind == "int" else "real numbers"
        raise RunFormatError(f"{name} must hold {what}, got dtype {array.dtype}")
    if array.ndim != len(shape) or any(
        want not in (-1, got) for want, got in zip(shape, array.shape, strict=True)
    ):
        dims = ["*" if d == -1 else str(d) for d in shape]
        expected = "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"
        raise RunFormatError(f"{name} has shape {array.shape}, expected {expected}")
    return array


def _finite(name: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise RunFormatError(f"{name} is not finite at index {where} ({array[where]})")


def _non_negative(name: str, array: np.ndarray) -> None:
    if array.size and array.min() < 0:
        where = tuple(int(i) for i in np.argwhere(array < 0)[0])
        raise RunFormatError(f"{name} is negative at index {where} ({array[where]})")


def _scalar(name: str, value: Any, kind: type) -> Any:
    array = np.asarray(value)
    if array.shape != () or array.dtype.kind not in {bool: "b", int: "iu"}.get(kind, "iuf"):
        got = (
            f"{array.item()!r} ({array.dtype})"
            if array.shape == ()
            else f"an array of shape {array.shape}"
        )
        raise RunFormatError(f"{name} must be a single {kind.__name__}, got {got}")
    return kind(array)


@dataclass
class EpisodeRecord:
    """One episode, as arrays (``T`` control steps, ``N`` robots).

    Attributes:
        t: ``(T + 1,)`` times [s].
        poses: ``(T + 1, N, 3)`` true poses.
        measured: ``(T + 1, N, 3)`` measured poses the policy saw.
        targets: ``(T + 1, N, 3)`` desired poses (errors are measured against these).
        commands: ``(T, N, 3)`` applied (clipped) commands.
        reference: ``(T + 1, 3)`` the leader's reference pose.
        collisions: ``(T, N)`` contacts that began at each step.
        rewards: ``(T, N)`` rewards.
        act_time: ``(T,)`` wall time of each ``policy.act`` call [s].
        solve_time: ``(T, N)`` per-robot solver time [s] (NaN for policies without one).
        cycle_time: ``(T,)`` DMPC cycle time [s] (``act_time`` for other policies).
        iterations: ``(T, N)`` solver iterations (zeros for policies without one).
        grid: The map.
        robot_radius: Disc radius [map units].
        agents: Agent names.
        leader: Leader index.
        layer: ``(N,)`` each robot's layer in the topology (0 for the leader).
        branch: ``(N,)`` +1 left branch, -1 right branch, 0 leader.
        goal: ``(2,)`` the leader's goal.
        reference_duration: When the reference ends [s].
        goal_tolerance: Termination tolerance of the leader [map units].
        slot_tolerance: Termination tolerance of the followers [map units].
        terminated: Whether the episode ended at the goal.
        extra_obstacles: ``(k, 4)`` the scenario's extra obstacles ``(row, col, rows, cols)``
            in cells, for the figures.
        meta: Free-form facts (scenario, seed, policy, fallbacks, content hash).
    """

    t: np.ndarray
    poses: np.ndarray
    measured: np.ndarray
    targets: np.ndarray
    commands: np.ndarray
    reference: np.ndarray
    collisions: np.ndarray
    rewards: np.ndarray
    act_time: np.ndarray
    solve_time: np.ndarray
    cycle_time: np.ndarray
    iterations: np.ndarray
    grid: GridMap
    robot_radius: float
    agents: list[str]
    leader: int
    layer: np.ndarray
    branch: np.ndarray
    goal: np.ndarray
    reference_duration: float
    goal_tolerance: float
    slot_tolerance: float
    terminated: bool
    extra_obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.int64))
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Checks shapes, dtypes and the values metrics rely on (linear in the record's size,
        a small fraction of a step's cost); raises :class:`RunFormatError`."""
        t = _array("t", self.t, (-1,))
        if len(t) < 1:
            raise RunFormatError("t is empty (a record holds at least the start time)")
        _finite("t", t)
        steps = np.diff(t)
        if steps.size and steps.min() <= 0:
            k = int(np.argmax(steps <= 0))
            raise RunFormatError(
                f"t is not increasing: t[{k + 1}] = {t[k + 1]} after t[{k}] = {t[k]}"
            )
        if isinstance(self.agents, str | bytes) or not all(isinstance(a, str) for a in self.agents):
            raise RunFormatError(f"agents must be a list of names, got {self.agents!r}")
        n, T = len(self.agents), len(t) - 1
        if n < 1 or len(set(self.agents)) != n:
            raise RunFormatError(f"agents must be distinct names, at least one: {self.agents}")
        for name in ("poses", "measured", "targets"):
            _finite(name, _array(name, getattr(self, name), (T + 1, n, 3)))
        _finite("reference", _array("reference", self.reference, (T + 1, 3)))
        _finite("commands", _array("commands", self.commands, (T, n, 3)))
        _non_negative("collisions", _array("collisions", self.collisions, (T, n), "int"))
        _array("rewards", self.rewards, (T, n))  # no metric reads them
        _non_negative("iterations", _array("iterations", self.iterations, (T, n), "int"))
        for name in ("act_time", "cycle_time"):
            array = _array(name, getattr(self, name), (T,))
            _finite(name, array)
            _non_negative(name, array)
        solve = _array("solve_time", self.solve_time, (T, n))
        # All NaN: a policy without a solver (record_episode's convention); else all real.
        if not np.isnan(solve).all():
            _finite("solve_time", solve)
            _non_negative("solve_time", solve)
        for name in ("layer", "branch"):
            _array(name, getattr(self, name), (n,), "int")
        _finite("goal", _array("goal", self.goal, (2,)))
        if not isinstance(self.grid, GridMap):
            raise RunFormatError(f"grid must be a GridMap, got {type(self.grid).__name__}")
        for name in ("robot_radius", "goal_tolerance", "slot_tolerance"):
            value = _scalar(name, getattr(self, name), float)
            if not (np.isfinite(value) and value > 0):
                raise RunFormatError(f"{name} must be a finite number > 0, got {value}")
        duration = _scalar("reference_duration", self.reference_duration, float)
        if not (np.isfinite(duration) and duration >= 0):
            raise RunFormatError(f"reference_duration must be finite and >= 0, got {duration}")
        leader = _scalar("leader", self.leader, int)
        if not 0 <= leader < n:
            raise RunFormatError(f"leader must be an index in [0, {n - 1}], got {leader}")
        _scalar("terminated", self.terminated, bool)
        _non_negative(
            "extra_obstacles", _array("extra_obstacles", self.extra_obstacles, (-1, 4), "int")
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as named arrays (the layout of ``run.npz``)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "grid":
                out["grid"] = value.occupancy
                out["resolution"] = np.float64(value.resolution)
                out["origin"] = np.asarray(value.origin, dtype=float)
            elif f.name == "meta":
                continue
            else:
                out[f.name] = np.asarray(value)
        return out

    @classmethod
    def array_names(cls) -> frozenset[str]:
        """The names :meth:`arrays` writes: the arrays of ``run.npz``."""
        return frozenset({f.name for f in fields(cls)} - {"meta"} | {"resolution", "origin"})

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], meta: dict | None = None) -> EpisodeRecord:
        """Inverse of :meth:`arrays`.

        Raises:
            RunFormatError: A missing array, or one of the wrong shape, type or values.
        """
        missing = sorted(cls.array_names() - set(data))
        if missing:
            raise RunFormatError(f"missing array(s) {', '.join(map(repr, missing))}")
        values = {}
        for f in fields(cls):
            if f.name == "grid":
                origin = _array("origin", data["origin"], (2,))
                resolution = _scalar("resolution", data["resolution"], float)
                try:  # GridMap checks its own arrays
                    values["grid"] = GridMap(
                        data["grid"], resolution, (float(origin[0]), float(origin[1]))
                    )
                except ValueError as exc:
                    raise RunFormatError(f"grid: {exc}") from None
            elif f.name == "meta":
                values["meta"] = dict(meta or {})
            elif f.name == "agents":
                agents = np.asarray(data["agents"])
                if agents.ndim != 1 or agents.dtype.kind not in "US":
                    raise RunFormatError(
                        f"agents must be a list of names, got dtype {agents.dtype} "
                        f"with shape {agents.shape}"
                    )
                values["agents"] = [str(a) for a in agents]
            elif f.name in (
                "robot_radius",
                "reference_duration",
                "goal_tolerance",
                "slot_tolerance",
            ):
                values[f.name] = _scalar(f.name, data[f.name], float)
            elif f.name == "leader":
                values["leader"] = _scalar("leader", data["leader"], int)
            elif f.name == "terminated":
                values["terminated"] = _scalar("terminated", data["terminated"], bool)
            else:
                values[f.name] = np.asarray(data[f.name])
        return cls(**values)

    def metrics(self) -> dict:
        """Every number of ``metrics.json``: per robot the position and heading errors (the
        true state against its target), collisions and minimum clearance; the formation's
        goal time, control effort, compute per step and, for a policy that reports solver
        times (the DMPC), the paper's Table 3."""
        pos = position_error(self.poses, self.targets)
        head = heading_error_deg(self.poses, self.targets)
        clearance = self.grid.clearance(self.poses[..., :2], self.robot_radius)
        hits = np.asarray(self.collisions).sum(axis=0)
        robots = {}
        for i, name in enumerate(self.agents):
            robots[name] = {
                "role": "leader" if i == self.leader else "follower",
                "pos_error": summary(pos[:, i]),
                "heading_error_deg": summary(head[:, i]),
                "collisions": int(hits[i]),
                "min_clearance": finite_or_none(clearance[:, i].min()),
            }
        reached = goal_reached_step(
            self.poses,
            self.targets,
            self.t,
            self.leader,
            np.asarray(self.goal),
            self.reference_duration,
            self.goal_tolerance,
            self.slot_tolerance,
        )
        out = {
            "robots": robots,
            "collisions": int(hits.sum()),
            "min_clearance": finite_or_none(clearance.min()),
            "goal_reached": reached is not None,
            "time_to_goal_s": None if reached is None else float(self.t[reached]),
            "steps": int(len(self.t) - 1),
            "mean_pos_error": float(pos.mean()),
            "mean_abs_heading_error_deg": float(np.abs(head).mean()),
        }
        if len(self.commands):
            out["control_effort"] = float(np.mean(np.sum(np.asarray(self.commands) ** 2, axis=-1)))
        # Table 3 only for policies that report solver times (the DMPC).
        if len(self.solve_time) and np.isfinite(self.solve_time).all():
            out["solver"] = solver_metrics(self.solve_time, self.cycle_time)
        out["compute_time_per_step_s"] = (
            float(np.mean(self.act_time)) if len(self.act_time) else 0.0
        )
        return out
