"""The task's rules that the env enforces and the evaluation scores: one definition each.

:func:`formation_at_goal` is the termination rule. The env (:mod:`vform_env.env`) ends an
episode with it, step by step; the metrics (:mod:`vform_eval.metrics`) find the first step
of a saved run at which it holds. Being one function over arrays, the two cannot disagree:
a run scored as reaching the goal at step ``k`` is one whose env terminated at step ``k``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["formation_at_goal"]


def formation_at_goal(
    poses: np.ndarray,
    targets: np.ndarray,
    time: np.ndarray | float,
    leader: int,
    goal: np.ndarray,
    reference_duration: float,
    goal_tolerance: float,
    slot_tolerance: float,
) -> np.ndarray:
    """Whether the formation is at the goal: the reference has ended (``time >=
    reference_duration``), the leader is within ``goal_tolerance`` of ``goal`` and every
    follower within ``slot_tolerance`` of its target (both inclusive; distances of the
    *true* positions, on the plane).

    Works on one step or on a whole history: the leading axes of ``poses``, ``targets`` and
    ``time`` are broadcast together.

    Args:
        poses: ``(..., N, 3)`` true poses (``(N, 3)`` for one step, ``(T + 1, N, 3)`` for a
            run).
        targets: ``(..., N, 3)`` each robot's target, from the true state.
        time: ``(...)`` time of each step [s].
        leader: The leader's index (every other robot is a follower).
        goal: ``(2,)`` the end of the leader's reference.
        reference_duration: When the reference ends [s].
        goal_tolerance: How close the leader must be to ``goal`` [map units].
        slot_tolerance: How close every follower must be to its target [map units].

    Returns:
        ``(...)`` bool: a numpy bool for one step, one entry per step for a history.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim == 2 and not time >= reference_duration:
        # One step before the reference ends, the env's case at almost every step: nothing
        # else to look at (a NaN time has not "ended" either).
        return np.False_
    goal = np.asarray(goal, dtype=float)
    if poses.ndim == 2:
        # One step after the reference's end: while the leader is still on its way (most
        # such steps), nothing else to look at either. The same subtraction and np.hypot as
        # below, on scalars: the same bits.
        dx, dy = poses[leader, 0] - goal[0], poses[leader, 1] - goal[1]
        if not np.hypot(dx, dy) <= goal_tolerance:
            return np.False_
    targets = np.asarray(targets, dtype=float)
    followers = np.arange(poses.shape[-2]) != leader
    to_goal = poses[..., leader, :2] - goal
    leader_at_goal = np.hypot(to_goal[..., 0], to_goal[..., 1]) <= goal_tolerance
    to_slot = poses[..., followers, :2] - targets[..., followers, :2]
    in_slot = np.all(np.hypot(to_slot[..., 0], to_slot[..., 1]) <= slot_tolerance, axis=-1)
    ended = np.asarray(time, dtype=float) >= reference_duration
    return ended & leader_at_goal & in_slot
