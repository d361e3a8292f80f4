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

from vform_env.config import FAILURE_MODES
from vform_env.gridmap import GridMap
from vform_eval.metrics import (
    finite_or_none,
    flying_mask,
    goal_reached_step,
    heading_error_deg,
    lineup_spans,
    moving_clearance,
    path_mask,
    position_error,
    solver_metrics,
    summary,
)
from vform_model.formation import FormationSpec

__all__ = ["MAX_MAGNITUDE", "OPTIONAL_ARRAYS", "EpisodeRecord", "RunFormatError"]

MAX_MAGNITUDE = 1e12
"""No episode records a coordinate, time, command or solve time beyond this (10^12 map
units, or s): a larger one is damage, and its square (errors, control effort) could
overflow the scores to infinity."""

OPTIONAL_ARRAYS = (
    "moving_obstacles",
    "moving_obstacle_radius",
    "failed_at",
    "failure_mode",
    "formation_spacing",
    "formation_half_angle_deg",
)
"""Arrays of ``run.npz`` that older runs lack: loaded as no moving obstacles, no failures
and an unknown formation spec (only needed to re-form a V after failures). They go in
pairs (centres and radii, steps and modes, spacing and angle): one without the other is a
damaged run."""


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
    big = np.abs(array) > MAX_MAGNITUDE
    if big.any():
        where = tuple(int(i) for i in np.argwhere(big)[0])
        raise RunFormatError(
            f"{name} is {array[where]:g} at index {where}, beyond +-{MAX_MAGNITUDE:g} "
            "(MAX_MAGNITUDE)"
        )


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
        moving_obstacles: ``(T + 1, M, 2)`` the moving obstacles' true centres after the
            reset and after each step [map units] (``M`` may be 0; ``None``: none).
        moving_obstacle_radius: ``(M,)`` their radii [map units], > 0.
        failed_at: ``(N,)`` the control step at whose end each robot failed, in ``[1, T]``,
            or ``-1``: never (``None``: no robot failed). From saved index ``failed_at`` on
            its rows hold what the env shows of a failed robot: its pose held (its target
            equal to it), zero commands; per-step arrays are padded (``rewards``,
            ``collisions``, ``iterations`` 0, ``solve_time`` NaN).
        failure_mode: ``(N,)`` ``"stop"`` or ``"remove"`` for a robot that failed, ``""``
            for one that did not (given with ``failed_at``).
        formation_spacing: The V's spacing [map units] (the env's ``FormationSpec``), with
            ``formation_half_angle_deg`` [deg]: how the survivors re-form the V after
            failures (:func:`vform_model.formation.reform`); ``None`` for older runs.
        formation_half_angle_deg: The V's branch half-angle [deg].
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
    moving_obstacles: np.ndarray | None = None
    moving_obstacle_radius: np.ndarray | None = None
    failed_at: np.ndarray | None = None
    failure_mode: np.ndarray | None = None
    formation_spacing: float | None = None
    formation_half_angle_deg: float | None = None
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
        self._check_failures(n, T)
        solve = _array("solve_time", self.solve_time, (T, n))
        # All NaN: a policy without a solver (record_episode's convention); else real
        # wherever a robot acted (NaN after it failed: it solves nothing).
        if not np.isnan(solve).all():
            acting = self.flying()[:-1]
            _finite("solve_time", np.where(acting, solve, 0.0))
            _non_negative("solve_time", np.where(acting, solve, 0.0))
        elif np.asarray(self.iterations).any():
            # A solver that iterated reports its times: all NaN there is a damaged record.
            raise RunFormatError(
                "solve_time is NaN throughout while iterations counts solver iterations"
            )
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
        self._check_moving(T)
        self._check_formation(n, leader)

    def _given(self, first: str, second: str) -> bool:
        """Whether the optional pair ``first``, ``second`` is given (both or neither)."""
        a, b = getattr(self, first) is not None, getattr(self, second) is not None
        if a != b:
            given, missing = (first, second) if a else (second, first)
            raise RunFormatError(f"{given} is given without {missing!r}")
        return a

    def _check_failures(self, n: int, T: int) -> None:
        """``failed_at`` and ``failure_mode`` (neither: nobody failed)."""
        if not self._given("failed_at", "failure_mode"):
            self.failed_at = np.full(n, -1, dtype=np.int64)
            self.failure_mode = np.full(n, "", dtype="<U6")
            return
        failed_at = _array("failed_at", self.failed_at, (n,), "int").astype(np.int64)
        bad = (failed_at != -1) & ((failed_at < 1) | (failed_at > T))
        if bad.any():
            i = int(np.argmax(bad))
            raise RunFormatError(
                f"failed_at of {self.agents[i]} is {failed_at[i]}, expected -1 (never) or a "
                f"step in [1, {T}]"
            )
        mode = np.asarray(self.failure_mode)
        if mode.shape != (n,) or mode.dtype.kind not in "US":
            raise RunFormatError(
                f"failure_mode must be ({n},) strings, got dtype {mode.dtype} of shape {mode.shape}"
            )
        mode = mode.astype(str)
        for i, (step, how) in enumerate(zip(failed_at.tolist(), mode.tolist(), strict=True)):
            expected = FAILURE_MODES if step >= 0 else ("",)
            if how not in expected:
                shown = " | ".join(repr(e) for e in expected)
                raise RunFormatError(
                    f"failure_mode of {self.agents[i]} is {how!r}, expected {shown} "
                    f"(failed_at {step})"
                )
        if (failed_at >= 0).sum() > n - 2:
            raise RunFormatError(
                f"failed_at: {(failed_at >= 0).sum()} of {n} robots failed, which leaves no V "
                "(at least two remain)"
            )
        self.failed_at, self.failure_mode = failed_at, mode

    def _check_moving(self, T: int) -> None:
        """The moving obstacles' centres and radii (neither: none)."""
        if not self._given("moving_obstacles", "moving_obstacle_radius"):
            self.moving_obstacles = np.zeros((T + 1, 0, 2))
            self.moving_obstacle_radius = np.zeros(0)
            return
        radius = _array("moving_obstacle_radius", self.moving_obstacle_radius, (-1,))
        _finite("moving_obstacle_radius", radius)
        if radius.size and radius.min() <= 0:
            m = int(np.argmax(radius <= 0))
            raise RunFormatError(f"moving_obstacle_radius[{m}] must be > 0, got {radius[m]}")
        centres = _array("moving_obstacles", self.moving_obstacles, (T + 1, len(radius), 2))
        _finite("moving_obstacles", centres)
        self.moving_obstacles = centres.astype(float, copy=False)
        self.moving_obstacle_radius = radius.astype(float, copy=False)

    def _check_formation(self, n: int, leader: int) -> None:
        """The V's spacing and angle: needed to re-form it after failures, and then checked
        against the saved topology."""
        spacing, angle = self.formation_spacing, self.formation_half_angle_deg
        if not self._given("formation_spacing", "formation_half_angle_deg"):
            if (self.failed_at >= 0).any():
                raise RunFormatError(
                    "robots failed (failed_at) but formation_spacing and "
                    "formation_half_angle_deg are missing: the re-formed V cannot be rebuilt"
                )
            return
        self.formation_spacing = _scalar("formation_spacing", spacing, float)
        self.formation_half_angle_deg = _scalar("formation_half_angle_deg", angle, float)
        if not (self.failed_at >= 0).any():
            return
        try:
            formation = self.formation_spec().build()
        except ValueError as exc:
            raise RunFormatError(f"formation: {exc}") from None
        if not (
            np.array_equal(formation.layer, self.layer)
            and np.array_equal(formation.branch, self.branch)
        ):
            raise RunFormatError(
                "layer/branch do not match the V of formation_spacing, "
                "formation_half_angle_deg and leader: the re-formed V would be wrong"
            )

    def formation_spec(self) -> FormationSpec | None:
        """The original V (``None`` when the run does not record its spacing and angle).

        Raises:
            ValueError: An invalid spec (a record checks it when robots failed).
        """
        if self.formation_spacing is None:
            return None
        return FormationSpec(
            num_robots=len(self.agents),
            spacing=self.formation_spacing,
            half_angle_deg=self.formation_half_angle_deg,
            leader_index=int(self.leader),
        )

    def flying(self) -> np.ndarray:
        """``(T + 1, N)`` bool: each robot is in the V at each saved index (before its
        failure; :func:`vform_eval.metrics.flying_mask`). ``flying()[:-1]`` marks the
        ``(T, N)`` per-step entries of robots that acted."""
        return flying_mask(self.failed_at, len(self.t) - 1)

    def on_path(self) -> np.ndarray:
        """``(T + 1, N)`` bool: each robot's path, its failure pose included
        (:func:`vform_eval.metrics.path_mask`)."""
        return path_mask(self.failed_at, len(self.t) - 1)

    def lineups(self) -> list[tuple[int, int, np.ndarray, int]]:
        """The V flown over the run as spans of saved indices
        (:func:`vform_eval.metrics.lineup_spans`: ``(start, stop, members, leader)``)."""
        try:
            return lineup_spans(self.failed_at, len(self.t) - 1, self.leader, self.formation_spec())
        except ValueError as exc:  # checked at construction; a record changed since
            raise RunFormatError(f"failed_at: {exc}") from None

    def leaders(self) -> np.ndarray:
        """``(T + 1,)`` the V's leader at each saved index (re-formed after failures)."""
        out = np.empty(len(self.t), dtype=np.int64)
        for start, stop, members, leader in self.lineups():
            out[start:stop] = members[leader]
        return out

    def failures(self) -> list[dict[str, Any]]:
        """``[{agent, step, time_s, mode}]`` of the robots that failed, in time order."""
        order = sorted(np.flatnonzero(self.failed_at >= 0), key=lambda i: (self.failed_at[i], i))
        return [
            {
                "agent": self.agents[i],
                "step": int(self.failed_at[i]),
                "time_s": float(self.t[self.failed_at[i]]),
                "mode": str(self.failure_mode[i]),
            }
            for i in order
        ]

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as named arrays (the layout of ``run.npz``)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "grid":
                out["grid"] = value.occupancy
                out["resolution"] = np.float64(value.resolution)
                out["origin"] = np.asarray(value.origin, dtype=float)
            elif f.name == "meta" or value is None:  # None: an older run's unknown spec
                continue
            else:
                out[f.name] = np.asarray(value)
        return out

    @classmethod
    def array_names(cls) -> frozenset[str]:
        """The names :meth:`arrays` writes: the arrays of ``run.npz``."""
        return frozenset({f.name for f in fields(cls)} - {"meta"} | {"resolution", "origin"})

    @classmethod
    def required_array_names(cls) -> frozenset[str]:
        """The arrays every ``run.npz`` holds (:data:`OPTIONAL_ARRAYS` are the others)."""
        return cls.array_names() - set(OPTIONAL_ARRAYS)

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], meta: dict | None = None) -> EpisodeRecord:
        """Inverse of :meth:`arrays`.

        Raises:
            RunFormatError: A missing array, or one of the wrong shape, type or values.
        """
        missing = sorted(cls.required_array_names() - set(data))
        if missing:
            raise RunFormatError(f"missing array(s) {', '.join(map(repr, missing))}")
        values = {}
        for f in fields(cls):
            if f.name == "grid":
                if np.asarray(data["grid"]).dtype != bool:
                    raise RunFormatError(
                        f"grid must be a bool array (run.npz stores occupancy as bool), got "
                        f"dtype {np.asarray(data['grid']).dtype}"
                    )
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
            elif f.name in OPTIONAL_ARRAYS and f.name not in data:
                values[f.name] = None  # an older run: the record's defaults
            elif f.name in ("formation_spacing", "formation_half_angle_deg"):
                values[f.name] = _scalar(f.name, data[f.name], float)
            else:
                values[f.name] = np.asarray(data[f.name])
        record = cls(**values)
        record._check_free_ends()
        return record

    def _check_free_ends(self) -> None:
        """Refuses a map on which this episode could not have been flown: the leader's
        reference starts and its goal lies in a free cell of every scenario."""
        grid = self.grid
        if grid.occupancy.all():
            raise RunFormatError("grid: every cell is occupied, so no robot flew in it")
        for label, point in (("start", self.reference[0, :2]), ("goal", self.goal)):
            point = np.asarray(point, dtype=float)
            if grid.contains(point[None])[0] and grid.is_occupied(point[None])[0]:
                raise RunFormatError(
                    f"grid: the {label} ({point[0]:.2f}, {point[1]:.2f}) lies in an occupied "
                    "cell, so it is not the map this episode flew"
                )

    def metrics(self) -> dict:
        """Every number of ``metrics.json``: per robot the position and heading errors (the
        true state against its target), collisions and minimum clearance (to the map's cells
        and the moving obstacles); the formation's goal time, control effort, compute per
        step, the failures and, for a policy that reports solver times (the DMPC), the
        paper's Table 3.

        A robot that failed is scored over its life only (:mod:`vform_eval.metrics`): errors
        while it flew, clearance along its path; the goal rule is the env's on the robots
        still flying, led by the re-formed V's leader.
        """
        T = len(self.t) - 1
        flying, path = self.flying(), self.on_path()
        acting = flying[:-1]
        pos = position_error(self.poses, self.targets)
        head = heading_error_deg(self.poses, self.targets)
        points = np.asarray(self.poses)[..., :2]
        static = self.grid.clearance(points, self.robot_radius)
        moving = moving_clearance(
            points, self.moving_obstacles, self.robot_radius, self.moving_obstacle_radius
        )
        static = np.where(path, static, np.inf)
        moving = np.where(path, moving, np.inf)
        clearance = np.minimum(static, moving)
        hits = np.where(acting, np.asarray(self.collisions), 0).sum(axis=0)
        has_moving = self.moving_obstacle_radius.size > 0
        everyone = bool(flying.all())  # no failure: whole arrays, as before failures existed
        robots = {}
        for i, name in enumerate(self.agents):
            alive = slice(None) if everyone else flying[:, i]
            robots[name] = {
                "role": "leader" if i == self.leader else "follower",
                "pos_error": summary(pos[alive, i]),
                "heading_error_deg": summary(head[alive, i]),
                "collisions": int(hits[i]),
                "min_clearance": finite_or_none(clearance[:, i].min()),
                "min_moving_clearance": finite_or_none(moving[:, i].min()) if has_moving else None,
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
            self.lineups(),
        )
        out = {
            "robots": robots,
            "collisions": int(hits.sum()),
            "min_clearance": finite_or_none(clearance.min()),
            "min_moving_clearance": finite_or_none(moving.min()) if has_moving else None,
            "moving_obstacles": int(self.moving_obstacle_radius.size),
            "failures": self.failures(),
            "goal_reached": reached is not None,
            "time_to_goal_s": None if reached is None else float(self.t[reached]),
            "steps": int(T),
            "mean_pos_error": float((pos if everyone else pos[flying]).mean()),
            "mean_abs_heading_error_deg": float(np.abs(head if everyone else head[flying]).mean()),
        }
        if len(self.commands):
            effort = np.sum(np.asarray(self.commands) ** 2, axis=-1)
            out["control_effort"] = float((effort if everyone else effort[acting]).mean())
        # Table 3 only for policies that report solver times (the DMPC).
        solve = np.asarray(self.solve_time, dtype=float)
        if not everyone:
            solve = np.where(acting, solve, np.nan)
        if len(solve) and not np.isnan(solve).all():
            out["solver"] = solver_metrics(solve, self.cycle_time)
        out["compute_time_per_step_s"] = (
            float(np.mean(self.act_time)) if len(self.act_time) else 0.0
        )
        return out
