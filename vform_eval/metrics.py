"""Episode metrics — the paper's Table 2 and Table 3 — computed from saved arrays alone.

Everything here is a pure function of what ``vform run`` saves in ``run.npz`` (poses,
targets, collisions, solve times, the map), so ``vform report`` recomputes every number.
Errors use the *true* state.

Conventions: position error ``|p_i - p_target,i|`` [map units]; heading error
``wrap(theta_i - theta_target,i)`` in degrees, signed; clearance the distance from the
robot's disc to the nearest occupied cell's square, negative on overlap, ``None`` on a map
without obstacles [map units].
"""

from __future__ import annotations

import numpy as np

from vform_model.geometry import wrap_to_pi
from vform_model.rules import formation_at_goal

__all__ = [
    "finite_or_none",
    "goal_reached_step",
    "heading_error_deg",
    "position_error",
    "solver_metrics",
    "summary",
]


def position_error(poses: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``(T, N)`` distance of each robot to its target."""
    gap = np.asarray(poses)[..., :2] - np.asarray(targets)[..., :2]
    return np.hypot(gap[..., 0], gap[..., 1])


def heading_error_deg(poses: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``(T, N)`` signed wrapped heading error ``theta - theta_target`` [deg]."""
    return np.rad2deg(wrap_to_pi(np.asarray(poses)[..., 2] - np.asarray(targets)[..., 2]))


def goal_reached_step(
    poses: np.ndarray,
    targets: np.ndarray,
    t: np.ndarray,
    leader: int,
    goal: np.ndarray,
    reference_duration: float,
    goal_tolerance: float,
    slot_tolerance: float,
) -> int | None:
    """First index at which the formation is at the goal, by the env's termination rule
    (:func:`vform_model.rules.formation_at_goal`, applied to every saved step)."""
    done = formation_at_goal(
        poses, targets, t, leader, goal, reference_duration, goal_tolerance, slot_tolerance
    )
    hits = np.flatnonzero(done)
    return int(hits[0]) if len(hits) else None


def finite_or_none(value: float) -> float | None:
    # A map without obstacles has infinite clearance, which JSON cannot hold: null.
    return float(value) if np.isfinite(value) else None


def summary(values: np.ndarray) -> dict[str, float]:
    return {"min": float(values.min()), "max": float(values.max()), "avg": float(values.mean())}


def solver_metrics(solve_time: np.ndarray, cycle_time: np.ndarray) -> dict[str, float | int]:
    """The paper's Table 3 from ``(T, N)`` per-robot solve times and ``(T,)`` cycle times [s].

    ``peak_mean_solve_s`` is the largest mean over robots of one step, at ``peak_step``
    (0-based control step).
    """
    solve_time = np.asarray(solve_time, dtype=float)
    per_step = solve_time.mean(axis=1)
    peak = int(np.argmax(per_step))
    return {
        "mean_solve_s": float(solve_time.mean()),
        "max_solve_s": float(solve_time.max()),
        "std_solve_s": float(solve_time.std()),
        "peak_mean_solve_s": float(per_step[peak]),
        "peak_step": peak,
        "mean_cycle_s": float(np.mean(cycle_time)),
    }
