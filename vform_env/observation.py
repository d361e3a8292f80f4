"""The observation vector, filled in one compiled pass per step.

The layout and each entry's bound are documented in :mod:`vform_env.env` (the bounds are
built by :mod:`vform_env.spaces`); this module only fills it, from targets the env computes
with :meth:`vform_model.formation.Formation.virtual_leader_targets`. It is compiled with
numba because a step of the env must cost microseconds, and at this size numpy's per-call
overhead, not arithmetic, would dominate.
"""

from __future__ import annotations

import numba
import numpy as np

from vform_model.geometry import wrap_to_pi

__all__ = ["fill_observations"]


@numba.njit(cache=True)
def fill_observations(
    measured: np.ndarray,
    targets: np.ndarray,
    commands: np.ndarray,
    leader: int,
    parent: np.ndarray,
    reference_pose: np.ndarray,
    reference_velocity: np.ndarray,
    slots: np.ndarray,
    cells: np.ndarray,
    cell_count: np.ndarray,
    obs_obstacles: int,
    obs_radius: float,
    role: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray,
) -> None:
    """Fills ``out`` ``(N, D)`` with every robot's observation (layout: :mod:`vform_env.env`),
    each entry clipped to ``[low, high]``.

    Args:
        measured: ``(N, 3)`` measured poses.
        targets: ``(N, 3)`` targets computed from the measured poses.
        commands: ``(N, 3)`` last applied body-frame commands.
        leader: Leader index.
        parent: ``(N,)`` parent indices, -1 for the leader.
        reference_pose: ``(3,)`` the reference now.
        reference_velocity: ``(3,)`` body-frame ``[v, 0, w]`` of the reference now.
        slots: ``(N, M)`` neighbour index per slot, -1 for an empty slot.
        cells: ``(N, K, 2)`` nearest obstacle-cell centres, nearest first.
        cell_count: ``(N,)`` valid entries of ``cells``.
        obs_obstacles: Obstacle slots in the observation.
        obs_radius: Cells farther than this are left out [map units].
        role: ``(N, 3)`` role features.
        low: ``(D,)`` lower bounds (float32 values, as float64).
        high: ``(D,)`` upper bounds (float32 values, as float64).
        out: ``(N, D)`` float32 output.
    """
    n = measured.shape[0]
    m = slots.shape[1]
    out[:] = 0.0
    for i in range(n):
        x, y, theta = measured[i, 0], measured[i, 1], measured[i, 2]
        c, s = np.cos(theta), np.sin(theta)
        out[i, 0] = commands[i, 0]
        out[i, 1] = commands[i, 1]
        out[i, 2] = commands[i, 2]
        dx, dy = targets[i, 0] - x, targets[i, 1] - y
        out[i, 3] = c * dx + s * dy
        out[i, 4] = -s * dx + c * dy
        out[i, 5] = wrap_to_pi(targets[i, 2] - theta)
        # The target's motion in the world frame, then in this robot's body frame.
        p = parent[i]
        if p < 0:
            rc, rs = np.cos(reference_pose[2]), np.sin(reference_pose[2])
            mx = rc * reference_velocity[0] - rs * reference_velocity[1]
            my = rs * reference_velocity[0] + rc * reference_velocity[1]
            mw = reference_velocity[2]
        else:
            pc, ps = np.cos(measured[p, 2]), np.sin(measured[p, 2])
            mx = pc * commands[p, 0] - ps * commands[p, 1]
            my = ps * commands[p, 0] + pc * commands[p, 1]
            mw = commands[p, 2]
        out[i, 6] = c * mx + s * my
        out[i, 7] = -s * mx + c * my
        out[i, 8] = mw
        for k in range(m):
            j = slots[i, k]
            if j < 0:
                continue
            dx, dy = measured[j, 0] - x, measured[j, 1] - y
            base = 9 + 4 * k
            out[i, base] = c * dx + s * dy
            out[i, base + 1] = -s * dx + c * dy
            out[i, base + 2] = wrap_to_pi(measured[j, 2] - theta)
            out[i, base + 3] = 1.0
        start = 9 + 4 * m
        for k in range(min(obs_obstacles, cell_count[i])):
            dx, dy = cells[i, k, 0] - x, cells[i, k, 1] - y
            if dx * dx + dy * dy > obs_radius * obs_radius:
                break
            base = start + 3 * k
            out[i, base] = c * dx + s * dy
            out[i, base + 1] = -s * dx + c * dy
            out[i, base + 2] = 1.0
        d = out.shape[1]
        out[i, d - 3] = role[i, 0]
        out[i, d - 2] = role[i, 1]
        out[i, d - 1] = role[i, 2]
        # Only saturates what the bounds call out of reach (a robot far outside the map, a
        # noise draw of many sigmas); bounds are float32 numbers, so the result is in them.
        for q in range(d):
            out[i, q] = min(max(out[i, q], low[q]), high[q])
