"""Fitting the V's end pose to the map, so that every episode can end (issue 15, item 3).

An episode ends when the leader is at the goal and every follower within ``slot_tolerance``
of its target (:func:`vform_model.rules.formation_at_goal`). A follower whose slot at the
goal lies in or against an obstacle never gets there (the obstacle barrier keeps it out),
so a V whose goal slots are blocked would fly until it is truncated. Every
:class:`~vform_env.scenario.Scenario` therefore fits the end pose of the V it flies before
any episode starts (:func:`fit_goal`), by this rule:

* **Blocked.** A slot is blocked when the centre of an occupied cell lies within
  ``obstacle_radius`` of it (``r_obs``, the env's ``obstacle_radius``: 2.5 times the
  scenario's ``length_scale`` unless the env is given another). Outside the map is free
  space, as it is for the env (a map has no walls around it).
* **Candidates.** The leader's end pose may turn by ``delta`` about the nominal heading, in
  steps of :data:`HEADING_STEP_DEG` up to :data:`MAX_HEADING_CHANGE_DEG` either way, and move
  back along the path by ``shift``, in :data:`SHIFT_STEPS` equal steps up to one V length
  (the *span*: the largest distance of a slot from the leader), never more than
  :data:`MAX_SHIFT_FRACTION` of the path. The nominal pose is the path's end, facing along
  the path, or facing ``goal_heading`` where the scenario asks for one (then every shifted
  candidate faces it too, before its turn).
* **Order.** The smallest change first: candidates are ranked by how far the farthest slot
  moves from its nominal place, ties by the smaller turn, then the smaller shift, then a
  left (counter-clockwise) turn before a right one. The first candidate whose every slot is
  free is the end pose; a V that fits as it is keeps its nominal pose.
* **Reference.** A shift ends the leader's path that much earlier (the path truncated at
  that arc length); a turn makes the reference end with a turn in place at the goal
  (:func:`~vform_env.trajectory.time_parameterize`'s ``final_heading``), slow enough that
  the outermost follower stays within ``v_max``. The slots are checked at the end pose only;
  on the way there the controllers' own obstacle avoidance applies as everywhere else.
* **No fit.** When no candidate frees every slot, the scenario is refused (``ValueError``
  naming the scenario, the goal and the blocked slots): an episode that cannot end is never
  started.

The result, a :class:`GoalFit`, says which slots moved and by how much; it is deterministic
(a pure function of the map, the path, the V, ``goal_heading`` and ``r_obs``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vform_env.gridmap import GridMap
from vform_env.trajectory import end_heading, resample_polyline, truncate_polyline
from vform_model.formation import FormationSpec

__all__ = [
    "HEADING_STEP_DEG",
    "MAX_HEADING_CHANGE_DEG",
    "MAX_SHIFT_FRACTION",
    "SHIFT_STEPS",
    "GoalFit",
    "fit_goal",
    "leader_path",
]

# Turns of the end pose tried [deg]: every multiple of the step up to the limit, either way.
HEADING_STEP_DEG = 5.0
MAX_HEADING_CHANGE_DEG = 90.0
# Shifts back along the path tried: this many equal steps up to one span of the V ...
SHIFT_STEPS = 16
# ... but never more than this fraction of the path's length.
MAX_SHIFT_FRACTION = 0.5
# Slots checked per batch (points), so that a 5000-robot V's candidates stay small in memory.
_BATCH_POINTS = 250_000
# Blocked slots a refusal lists before "and N more".
_LISTED = 6


@dataclass(frozen=True)
class GoalFit:
    """Where the V ends, and how that differs from where its path alone would end it.

    Attributes:
        heading_change_deg: The turn of the end pose from the nominal heading [deg]
            (positive: counter-clockwise).
        shift: How far the goal moved back along the path [map units].
        end_pose: ``(x, y, theta)`` the leader's fitted end pose [map units, rad].
        nominal_pose: ``(x, y, theta)`` its nominal end pose: the path's end, facing along
            the path or ``goal_heading`` [map units, rad].
        final_heading: The heading the reference must turn to at its end [rad], or ``None``
            when it ends facing along its path.
        blocked: Robots whose nominal slot was blocked, by index.
        moved: ``(robot, distance)`` for every robot whose end slot moved from its nominal
            place, by index, with how far [map units].
        obstacle_radius: ``r_obs`` the slots were checked against [map units].
    """

    heading_change_deg: float
    shift: float
    end_pose: tuple[float, float, float]
    nominal_pose: tuple[float, float, float]
    final_heading: float | None
    blocked: tuple[int, ...]
    moved: tuple[tuple[int, float], ...]
    obstacle_radius: float

    @property
    def changed(self) -> bool:
        """Whether the fit moved the end pose at all."""
        return self.heading_change_deg != 0.0 or self.shift != 0.0

    def hash_meta(self) -> dict:
        """What a scenario's content hash covers of the fit (rounded like the path)."""
        return {
            "heading_change_deg": round(self.heading_change_deg, 6),
            "shift": round(self.shift, 6),
        }

    def as_dict(self) -> dict:
        """The JSON form for metrics and run metadata; robots named ``robot_<i>``."""
        return {
            "changed": self.changed,
            "heading_change_deg": round(self.heading_change_deg, 6),
            "shift": round(self.shift, 6),
            "end_pose": [round(v, 6) for v in self.end_pose],
            "nominal_end_pose": [round(v, 6) for v in self.nominal_pose],
            "obstacle_radius": self.obstacle_radius,
            "blocked": [f"robot_{i}" for i in self.blocked],
            "moved": {f"robot_{i}": round(d, 6) for i, d in self.moved},
        }


def leader_path(path: np.ndarray, shift: float, spacing: float) -> np.ndarray:
    """The leader's path as the reference follows it: ``path`` without its last ``shift``
    map units, resampled every ``spacing``."""
    path = np.asarray(path, dtype=float)
    if shift > 0:
        length = float(np.sum(np.hypot(*np.diff(path, axis=0).T)))
        path = truncate_polyline(path, length - shift)
    return resample_polyline(path, spacing)


def _slots(poses: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``(C, N, 2)`` slot positions of the V ``offsets`` ``(N, 2)`` for leader poses ``(C, 3)``."""
    cos, sin = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    x = poses[:, 0, None] + cos * offsets[None, :, 0] - sin * offsets[None, :, 1]
    y = poses[:, 1, None] + sin * offsets[None, :, 0] + cos * offsets[None, :, 1]
    return np.stack((x, y), axis=-1)


def _free(grid: GridMap, points: np.ndarray, radius: float) -> np.ndarray:
    """Whether each point ``(P, 2)`` has no occupied cell centre within ``radius``. Off the
    map counts as free, as it is for the env (the map has no walls around it)."""
    _, near = grid.nearest_cells(points, 1, max_distance=radius)
    return ~near[:, 0]


def fit_goal(
    grid: GridMap,
    path: np.ndarray,
    formation: FormationSpec,
    obstacle_radius: float,
    spacing: float,
    goal_heading_deg: float | None = None,
    name: str = "custom",
) -> GoalFit:
    """The end pose of ``formation`` on ``path``, fitted so that every slot is free (the
    module docstring's rule).

    Args:
        grid: The map.
        path: ``(K, 2)`` the leader's path [map units].
        formation: The V flown.
        obstacle_radius: ``r_obs`` [map units].
        spacing: The reference's resampling step (:func:`leader_path`) [map units].
        goal_heading_deg: The heading the V should end facing [deg], ``None``: along the path.
        name: The scenario's name, for the error message.

    Raises:
        ValueError: No end pose within the limits frees every slot (one line naming the
            scenario, the goal and the blocked slots).
    """
    offsets = np.asarray(formation.build().offsets, dtype=float)
    full = leader_path(path, 0.0, spacing)
    base = end_heading(full) if goal_heading_deg is None else float(np.deg2rad(goal_heading_deg))
    nominal = np.array([full[-1, 0], full[-1, 1], base])
    nominal_slots = _slots(nominal[None], offsets)[0]
    free = _free(grid, nominal_slots, obstacle_radius)
    pose_tuple = tuple(float(v) for v in nominal)
    final = None if goal_heading_deg is None else base
    if free.all():
        return GoalFit(0.0, 0.0, pose_tuple, pose_tuple, final, (), (), float(obstacle_radius))
    blocked = tuple(int(i) for i in np.flatnonzero(~free))

    length = float(np.sum(np.hypot(*np.diff(np.asarray(path, dtype=float), axis=0).T)))
    span = float(np.hypot(*offsets.T).max())
    max_shift = min(span, MAX_SHIFT_FRACTION * length)
    shifts = max_shift * np.arange(SHIFT_STEPS + 1) / SHIFT_STEPS
    turns = round(MAX_HEADING_CHANGE_DEG / HEADING_STEP_DEG)
    deltas = HEADING_STEP_DEG * np.arange(-turns, turns + 1)
    ends = np.empty((len(shifts), 3))
    for k, shift in enumerate(shifts):
        points = full if k == 0 else leader_path(path, shift, spacing)
        heading = base if goal_heading_deg is not None else end_heading(points)
        ends[k] = points[-1, 0], points[-1, 1], heading
    shift_index = np.repeat(np.arange(len(shifts)), len(deltas))
    delta_deg = np.tile(deltas, len(shifts))
    poses = ends[shift_index].copy()
    poses[:, 2] += np.deg2rad(delta_deg)

    batch = max(1, _BATCH_POINTS // len(offsets))
    farthest = np.empty(len(poses))
    for start in range(0, len(poses), batch):
        moved = _slots(poses[start : start + batch], offsets) - nominal_slots[None]
        farthest[start : start + batch] = np.hypot(moved[..., 0], moved[..., 1]).max(axis=1)
    # Smallest change first; ties: smaller turn, smaller shift, left before right.
    order = np.lexsort((delta_deg < 0, shift_index, np.abs(delta_deg), np.round(farthest, 9)))
    for start in range(0, len(order), batch):
        chosen = order[start : start + batch]
        slots = _slots(poses[chosen], offsets)
        ok = _free(grid, slots.reshape(-1, 2), obstacle_radius).reshape(len(chosen), -1).all(1)
        if ok.any():
            best = int(chosen[int(np.argmax(ok))])
            break
    else:
        raise ValueError(
            _refusal(grid, name, nominal, nominal_slots, blocked, obstacle_radius, max_shift)
        )
    distance = np.hypot(*(_slots(poses[best, None], offsets)[0] - nominal_slots).T)
    turn = float(delta_deg[best])
    pose = tuple(float(v) for v in poses[best])
    return GoalFit(
        heading_change_deg=turn,
        shift=float(shifts[shift_index[best]]),
        end_pose=pose,
        nominal_pose=pose_tuple,
        final_heading=pose[2] if (turn != 0.0 or goal_heading_deg is not None) else None,
        blocked=blocked,
        moved=tuple((int(i), float(distance[i])) for i in np.flatnonzero(distance > 1e-9)),
        obstacle_radius=float(obstacle_radius),
    )


def _refusal(
    grid: GridMap,
    name: str,
    nominal: np.ndarray,
    slots: np.ndarray,
    blocked: tuple[int, ...],
    radius: float,
    max_shift: float,
) -> str:
    """The one-line message of a V that fits nowhere."""
    centres, _ = grid.nearest_cells(slots[list(blocked)], 1, max_distance=radius)
    parts = []
    for k, robot in enumerate(blocked[:_LISTED]):
        gap = float(np.hypot(*(centres[k, 0] - slots[robot])))
        parts.append(f"robot_{robot} {gap:.2f} from an obstacle cell")
    if len(blocked) > _LISTED:
        parts.append(f"and {len(blocked) - _LISTED} more")
    return (
        f"scenario {name!r}: the V cannot finish at the goal ({nominal[0]:.2f}, "
        f"{nominal[1]:.2f}): blocked slots {', '.join(parts)} (r_obs {radius:g}), and no end "
        f"pose turned up to {MAX_HEADING_CHANGE_DEG:g} deg either way and shifted up to "
        f"{max_shift:.2f} back along the path frees them all"
    )
