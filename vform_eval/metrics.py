"""Episode metrics — the paper's Table 2 and Table 3 — computed from saved arrays alone.

Everything here is a pure function of what ``vform run`` saves in ``run.npz`` (poses,
targets, collisions, solve times, the map, the moving obstacles' centres, when robots
failed), so ``vform report`` recomputes every number. Errors use the *true* state.

Conventions: position error ``|p_i - p_target,i|`` [map units]; heading error
``wrap(theta_i - theta_target,i)`` in degrees, signed; clearance the distance from the
robot's disc to the nearest occupied cell's square or moving obstacle's disc (surface to
surface), negative on overlap, ``None`` on a map without obstacles [map units].

Failures: ``failed_at[i]`` is the control step at whose end robot ``i`` failed (``-1``:
never), so saved index ``k`` (the state after step ``k``) is the first one without it. A
robot *flies* at index ``k`` while ``k < failed_at[i]`` (:func:`flying_mask`): errors and
the goal rule count those indices only (from ``failed_at`` on, the env sets its target to
its own pose). Its *path* (:func:`path_mask`) includes index ``failed_at`` too, the pose it
reached under control when it failed: clearances count the path. The V the others fly
after failures is :func:`vform_model.formation.reform`'s, lifted to the original indices by
:meth:`vform_env.agents.Lineup.of` (:func:`lineup_spans`), exactly as the env re-forms it.
"""

from __future__ import annotations

import itertools

import numpy as np

from vform_env.agents import Lineup
from vform_model.formation import FormationSpec
from vform_model.geometry import wrap_to_pi
from vform_model.rules import formation_at_goal

__all__ = [
    "finite_or_none",
    "flying_mask",
    "goal_reached_step",
    "heading_error_deg",
    "lineup_spans",
    "moving_clearance",
    "path_mask",
    "position_error",
    "solver_metrics",
    "summary",
]

# Pairwise robot-disc distances evaluated per chunk of saved steps, about this many at once.
_CHUNK = 2_000_000


def position_error(poses: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``(T, N)`` distance of each robot to its target."""
    gap = np.asarray(poses)[..., :2] - np.asarray(targets)[..., :2]
    return np.hypot(gap[..., 0], gap[..., 1])


def heading_error_deg(poses: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``(T, N)`` signed wrapped heading error ``theta - theta_target`` [deg]."""
    return np.rad2deg(wrap_to_pi(np.asarray(poses)[..., 2] - np.asarray(targets)[..., 2]))


def flying_mask(failed_at: np.ndarray, steps: int) -> np.ndarray:
    """``(steps + 1, N)`` bool: robot ``i`` is in the V at saved index ``k`` (``k <
    failed_at[i]``, or it never failed). Row ``k`` of a ``(T, N)`` per-step array (step
    ``k + 1``) belongs to a robot that acted in it iff ``flying[k]``."""
    failed_at = np.asarray(failed_at, dtype=np.int64)
    k = np.arange(steps + 1)[:, None]
    return (failed_at < 0) | (k < failed_at)


def path_mask(failed_at: np.ndarray, steps: int) -> np.ndarray:
    """``(steps + 1, N)`` bool: index ``k`` is on robot ``i``'s path (``k <= failed_at[i]``,
    or it never failed): where it went under control, its failure pose included."""
    failed_at = np.asarray(failed_at, dtype=np.int64)
    k = np.arange(steps + 1)[:, None]
    return (failed_at < 0) | (k <= failed_at)


def lineup_spans(
    failed_at: np.ndarray, steps: int, leader: int, spec: FormationSpec | None
) -> list[tuple[int, int, np.ndarray, int]]:
    """The V flown over the run, as ``(start, stop, members, leader)`` spans of saved
    indices ``start <= k < stop``: ``members`` the robots flying (original indices, sorted),
    ``leader`` the position in ``members`` of the V's leader (re-formed by
    :meth:`vform_env.agents.Lineup.of` after failures).

    Args:
        failed_at: ``(N,)`` failure steps (``-1``: never).
        steps: ``T``, the control steps of the run.
        leader: The original V's leader.
        spec: The original V (needed only when some robot failed).

    Raises:
        ValueError: Failures without ``spec``, or too few robots left to re-form a V.
    """
    failed_at = np.asarray(failed_at, dtype=np.int64)
    n = len(failed_at)
    changes = sorted({int(s) for s in failed_at if s >= 0})
    bounds = [0, *changes, steps + 1]
    spans = []
    for start, stop in itertools.pairwise(bounds):
        alive = (failed_at < 0) | (failed_at > start)
        if alive.all():
            spans.append((start, stop, np.arange(n, dtype=np.int64), int(leader)))
            continue
        if spec is None:
            raise ValueError("robots failed but the formation spec is unknown: cannot re-form")
        lineup = Lineup.of(spec, alive)
        spans.append((start, stop, np.asarray(lineup.members), int(lineup.formation.leader)))
    return spans


def goal_reached_step(
    poses: np.ndarray,
    targets: np.ndarray,
    t: np.ndarray,
    leader: int,
    goal: np.ndarray,
    reference_duration: float,
    goal_tolerance: float,
    slot_tolerance: float,
    spans: list[tuple[int, int, np.ndarray, int]] | None = None,
) -> int | None:
    """First index at which the formation is at the goal, by the env's termination rule
    (:func:`vform_model.rules.formation_at_goal`, applied to every saved step).

    ``spans`` (:func:`lineup_spans`): after failures, the rule is applied at each index to
    the robots flying then, with the re-formed V's leader, as the env applies it; ``None``:
    every robot, ``leader`` leading, throughout.
    """
    if spans is None:
        spans = [(0, len(t), np.arange(np.shape(poses)[1]), leader)]
    poses, targets, t = np.asarray(poses), np.asarray(targets), np.asarray(t)
    for start, stop, members, local_leader in spans:
        done = formation_at_goal(
            poses[start:stop][:, members],
            targets[start:stop][:, members],
            t[start:stop],
            local_leader,
            goal,
            reference_duration,
            goal_tolerance,
            slot_tolerance,
        )
        hits = np.flatnonzero(done)
        if len(hits):
            return int(start + hits[0])
    return None


def moving_clearance(
    points: np.ndarray, centres: np.ndarray, robot_radius: float, radii: np.ndarray
) -> np.ndarray:
    """``(T + 1, N)`` distance from each robot's disc to the nearest moving obstacle's disc
    (surface to surface, negative on overlap; ``inf`` without moving obstacles) [map units].

    Args:
        points: ``(T + 1, N, 2)`` robot centres.
        centres: ``(T + 1, M, 2)`` moving obstacle centres at the same indices.
        robot_radius: Robot disc radius [map units].
        radii: ``(M,)`` moving obstacle radii [map units].
    """
    points = np.asarray(points, dtype=float)
    centres = np.asarray(centres, dtype=float)
    radii = np.asarray(radii, dtype=float)
    steps, n = points.shape[:2]
    m = centres.shape[1]
    out = np.full((steps, n), np.inf)
    if m == 0 or n == 0:
        return out
    chunk = max(1, _CHUNK // (n * m))
    for start in range(0, steps, chunk):
        stop = min(steps, start + chunk)
        gap = points[start:stop, :, None, :] - centres[start:stop, None, :, :]
        distance = np.hypot(gap[..., 0], gap[..., 1]) - radii
        out[start:stop] = distance.min(axis=-1) - robot_radius
    return out


def finite_or_none(value: float) -> float | None:
    # A map without obstacles has infinite clearance, which JSON cannot hold: null.
    return float(value) if np.isfinite(value) else None


def summary(values: np.ndarray) -> dict[str, float]:
    return {"min": float(values.min()), "max": float(values.max()), "avg": float(values.mean())}


def solver_metrics(solve_time: np.ndarray, cycle_time: np.ndarray) -> dict[str, float | int]:
    """The paper's Table 3 from ``(T, N)`` per-robot solve times and ``(T,)`` cycle times [s].

    ``peak_mean_solve_s`` is the largest mean over robots of one step, at ``peak_step``
    (0-based control step). NaN entries (robots that had failed, which solve nothing) are
    left out of every statistic.
    """
    solve_time = np.asarray(solve_time, dtype=float)
    if np.isnan(solve_time).any():
        mean, top, std = np.nanmean, np.nanmax, np.nanstd
    else:
        mean, top, std = np.mean, np.max, np.std
    per_step = mean(solve_time, axis=1)
    peak = int(np.argmax(per_step))
    return {
        "mean_solve_s": float(mean(solve_time)),
        "max_solve_s": float(top(solve_time)),
        "std_solve_s": float(std(solve_time)),
        "peak_mean_solve_s": float(per_step[peak]),
        "peak_step": peak,
        "mean_cycle_s": float(np.mean(cycle_time)),
    }
