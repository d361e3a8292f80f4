"""The observation vector, filled in one compiled pass per step: layout ``v1`` or ``v2``.

The layouts and each entry's bound are documented in :mod:`vform_env.env` (the bounds are
built by :mod:`vform_env.spaces`); this module only fills them, from targets the env computes
with :meth:`vform_model.formation.Formation.virtual_leader_targets`. ``v1``
(:func:`fill_observations`) is in map units; ``v2`` (:func:`fill_observations_v2`) is
normalised entry by entry (lengths by the V's spacing or a sensor's range, speeds by the
action box) and replaces v1's list of obstacle cells by the free range in body-frame
sectors, with the nearest robots of the range sensor added. It is compiled with numba
because a step of the env must cost microseconds, and at this size numpy's per-call
overhead, not arithmetic, would dominate.
"""

from __future__ import annotations

import numba
import numpy as np

from vform_model.geometry import offset_point, wrap_to_pi

__all__ = [
    "AGE_SCALE",
    "OBS_LAYOUTS",
    "OBS_SPAN",
    "fill_observations",
    "fill_observations_v2",
    "targets_from_parents",
]

OBS_LAYOUTS = ("v1", "v2")
"""The observation layouts (the ``observation`` option)."""
OBS_SPAN = 10.0
"""v2's bound on a position entry measured in V spacings (the error to the target, a
neighbour's offset): a robot ten spacings off is far off, however far."""
AGE_SCALE = 100.0
"""v2's unit of a message age [steps]: ages are clipped to ``[-1, AGE_SCALE]`` steps and
divided by it."""


@numba.njit(cache=True)
def targets_from_parents(
    parent_poses: np.ndarray,
    parent: np.ndarray,
    relative: np.ndarray,
    leader: int,
    leader_target: np.ndarray,
    out: np.ndarray,
) -> None:
    """Each robot's target from the pose it has of its parent (``out`` ``(N, 3)``).

    The leader's is ``leader_target``; follower ``i``'s is ``parent_poses[i]`` composed with
    its slot in the parent's frame, ``relative[i]``, heading the parent's; a robot without a
    parent that is not the leader (a failed one) keeps whatever ``out`` held.
    """
    for i in range(parent.shape[0]):
        if parent[i] < 0:
            continue
        x, y, theta = parent_poses[i, 0], parent_poses[i, 1], parent_poses[i, 2]
        out[i, 0], out[i, 1] = offset_point(x, y, theta, relative[i, 0], relative[i, 1])
        out[i, 2] = theta
    out[leader, 0] = leader_target[0]
    out[leader, 1] = leader_target[1]
    out[leader, 2] = leader_target[2]


@numba.njit(cache=True)
def _target_motion(
    i: int,
    parent: np.ndarray,
    parent_poses: np.ndarray,
    parent_commands: np.ndarray,
    reference_pose: np.ndarray,
    reference_velocity: np.ndarray,
) -> tuple[float, float, float]:
    """Robot ``i``'s target's motion in the world frame ``(vx, vy, w)``: the leader's
    reference velocity, a follower's parent's last command (as received)."""
    p = parent[i]
    if p < 0:
        rc, rs = np.cos(reference_pose[2]), np.sin(reference_pose[2])
        mx = rc * reference_velocity[0] - rs * reference_velocity[1]
        my = rs * reference_velocity[0] + rc * reference_velocity[1]
        return mx, my, reference_velocity[2]
    pc, ps = np.cos(parent_poses[i, 2]), np.sin(parent_poses[i, 2])
    mx = pc * parent_commands[i, 0] - ps * parent_commands[i, 1]
    my = ps * parent_commands[i, 0] + pc * parent_commands[i, 1]
    return mx, my, parent_commands[i, 2]


@numba.njit(cache=True)
def fill_observations(
    measured: np.ndarray,
    targets: np.ndarray,
    commands: np.ndarray,
    parent_poses: np.ndarray,
    parent_commands: np.ndarray,
    parent: np.ndarray,
    reference_pose: np.ndarray,
    reference_velocity: np.ndarray,
    slots: np.ndarray,
    neighbour_poses: np.ndarray,
    cells: np.ndarray,
    cell_count: np.ndarray,
    obs_obstacles: int,
    obs_radius: float,
    moving_position: np.ndarray,
    moving_velocity: np.ndarray,
    moving_radius: np.ndarray,
    moving_mask: np.ndarray,
    obs_moving: int,
    ages: np.ndarray,
    obs_ages: bool,
    role: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray,
) -> None:
    """Fills ``out`` ``(N, D)`` with every robot's observation (layout: :mod:`vform_env.env`),
    each entry clipped to ``[low, high]``.

    Args:
        measured: ``(N, 3)`` measured poses.
        targets: ``(N, 3)`` targets computed from what each robot has of its parent
            (:func:`targets_from_parents`).
        commands: ``(N, 3)`` last applied body-frame commands.
        parent_poses: ``(N, 3)`` each follower's parent's pose as last received.
        parent_commands: ``(N, 3)`` the parent's last command, received with that pose.
        parent: ``(N,)`` parent indices, -1 for the leader (and failed robots).
        reference_pose: ``(3,)`` the reference now.
        reference_velocity: ``(3,)`` body-frame ``[v, 0, w]`` of the reference now.
        slots: ``(N, M)`` neighbour index per slot, -1 for an empty slot.
        neighbour_poses: ``(N, M, 3)`` each slot's pose as last received.
        cells: ``(N, K, 2)`` nearest obstacle-cell centres, nearest first.
        cell_count: ``(N,)`` valid entries of ``cells``.
        obs_obstacles: Obstacle slots in the observation.
        obs_radius: Cells farther than this are left out [map units].
        moving_position, moving_velocity: ``(N, P, 2)`` sensed moving obstacles, nearest
            first (:func:`vform_env.infos.sense_moving`).
        moving_radius: ``(N, P)`` their radii.
        moving_mask: ``(N, P)`` bool, which slots hold one.
        obs_moving: Moving-obstacle slots in the observation (``<= P``).
        ages: ``(N, M)`` the age of each neighbour slot's latest message [steps].
        obs_ages: Whether the ages follow the moving-obstacle slots.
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
        mx, my, mw = _target_motion(
            i, parent, parent_poses, parent_commands, reference_pose, reference_velocity
        )
        out[i, 6] = c * mx + s * my
        out[i, 7] = -s * mx + c * my
        out[i, 8] = mw
        for k in range(m):
            j = slots[i, k]
            if j < 0:
                continue
            dx, dy = neighbour_poses[i, k, 0] - x, neighbour_poses[i, k, 1] - y
            base = 9 + 4 * k
            out[i, base] = c * dx + s * dy
            out[i, base + 1] = -s * dx + c * dy
            out[i, base + 2] = wrap_to_pi(neighbour_poses[i, k, 2] - theta)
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
        start += 3 * obs_obstacles
        for k in range(obs_moving):
            if not moving_mask[i, k]:
                break
            dx, dy = moving_position[i, k, 0] - x, moving_position[i, k, 1] - y
            vx, vy = moving_velocity[i, k, 0], moving_velocity[i, k, 1]
            base = start + 6 * k
            out[i, base] = c * dx + s * dy
            out[i, base + 1] = -s * dx + c * dy
            out[i, base + 2] = c * vx + s * vy
            out[i, base + 3] = -s * vx + c * vy
            out[i, base + 4] = moving_radius[i, k]
            out[i, base + 5] = 1.0
        start += 6 * obs_moving
        if obs_ages:
            for k in range(m):
                out[i, start + k] = ages[i, k]
        d = out.shape[1]
        out[i, d - 3] = role[i, 0]
        out[i, d - 2] = role[i, 1]
        out[i, d - 1] = role[i, 2]
        # Only saturates what the bounds call out of reach (a robot far outside the map, a
        # noise draw of many sigmas); bounds are float32 numbers, so the result is in them.
        for q in range(d):
            out[i, q] = min(max(out[i, q], low[q]), high[q])


@numba.njit(cache=True)
def _ray_ranges(
    x,
    y,
    theta,
    cells,
    count,
    cell_half,
    moving_position,
    moving_radius,
    moving_mask,
    robot_radius,
    free,
):
    """How far the robot's disc can travel along each sector's centre bearing before it
    touches a cell (its circumscribed disc) or a moving disc, into ``free`` (capped)."""
    sectors = free.shape[0]
    width = 2.0 * np.pi / sectors
    cell_r = cell_half * np.sqrt(2.0) + robot_radius
    for q in range(sectors):
        bearing = theta - np.pi + (q + 0.5) * width
        ux, uy = np.cos(bearing), np.sin(bearing)
        best = free[q]
        for k in range(count + moving_mask.shape[0]):
            if k < count:
                dx, dy, radius = cells[k, 0] - x, cells[k, 1] - y, cell_r
            else:
                j = k - count
                if not moving_mask[j]:
                    break
                dx, dy = moving_position[j, 0] - x, moving_position[j, 1] - y
                radius = moving_radius[j] + robot_radius
            along = dx * ux + dy * uy
            off2 = dx * dx + dy * dy - along * along
            r2 = radius * radius
            if off2 > r2:
                continue
            t = along - np.sqrt(r2 - off2)
            if t < best and along + np.sqrt(r2 - off2) > 0.0:
                best = max(t, 0.0)
        free[q] = best


@numba.njit(cache=True)
def fill_observations_v2(
    measured: np.ndarray,
    targets: np.ndarray,
    commands: np.ndarray,
    parent_poses: np.ndarray,
    parent_commands: np.ndarray,
    parent: np.ndarray,
    reference_pose: np.ndarray,
    reference_velocity: np.ndarray,
    slots: np.ndarray,
    neighbour_poses: np.ndarray,
    cells: np.ndarray,
    cell_count: np.ndarray,
    cell_half: float,
    sectors: int,
    obs_radius: float,
    nearby_index: np.ndarray,
    nearby_poses: np.ndarray,
    obs_robots: int,
    sensing_radius: float,
    moving_position: np.ndarray,
    moving_velocity: np.ndarray,
    moving_radius: np.ndarray,
    moving_mask: np.ndarray,
    obs_moving: int,
    ages: np.ndarray,
    obs_ages: bool,
    role: np.ndarray,
    robot_radius: float,
    spacing: float,
    bound: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    out: np.ndarray,
    rays: bool = False,
) -> None:
    """Fills ``out`` ``(N, D)`` with every robot's v2 observation (layout:
    :mod:`vform_env.env`), each entry clipped to ``[low, high]``.

    The arguments :func:`fill_observations` takes mean the same here; the others:

    Args:
        cell_half: Half an obstacle cell's side [map units].
        sectors: Body-frame sectors S of the free range (``obs_sectors``).
        obs_radius: Range of the sectors [map units].
        nearby_index: ``(N, K)`` the range sensor's robots, nearest first, ``-1`` padding.
        nearby_poses: ``(N, K, 3)`` their measured poses.
        obs_robots: Robot slots R (``obs_robots``), the first R of ``nearby_index``.
        sensing_radius: The range sensor's radius [map units].
        robot_radius: [map units].
        spacing: The V's spacing, the unit of the target and neighbour entries [map units].
        bound: ``(3,)`` the action box's upper bounds ``[v_max, v_max, w_max]``.
    """
    n = measured.shape[0]
    m = slots.shape[1]
    width = 2.0 * np.pi / sectors if sectors > 0 else 1.0
    free = np.empty(max(sectors, 1))
    out[:] = 0.0
    for i in range(n):
        x, y, theta = measured[i, 0], measured[i, 1], measured[i, 2]
        c, s = np.cos(theta), np.sin(theta)
        for q in range(3):
            out[i, q] = commands[i, q] / bound[q]
        dx, dy = targets[i, 0] - x, targets[i, 1] - y
        out[i, 3] = (c * dx + s * dy) / spacing
        out[i, 4] = (-s * dx + c * dy) / spacing
        out[i, 5] = wrap_to_pi(targets[i, 2] - theta) / np.pi
        mx, my, mw = _target_motion(
            i, parent, parent_poses, parent_commands, reference_pose, reference_velocity
        )
        out[i, 6] = (c * mx + s * my) / bound[0]
        out[i, 7] = (-s * mx + c * my) / bound[0]
        out[i, 8] = mw / bound[2]
        for k in range(m):
            j = slots[i, k]
            if j < 0:
                continue
            dx, dy = neighbour_poses[i, k, 0] - x, neighbour_poses[i, k, 1] - y
            base = 9 + 4 * k
            out[i, base] = (c * dx + s * dy) / spacing
            out[i, base + 1] = (-s * dx + c * dy) / spacing
            out[i, base + 2] = wrap_to_pi(neighbour_poses[i, k, 2] - theta) / np.pi
            out[i, base + 3] = 1.0
        # The free range in each body-frame sector: the gap from the robot's disc to the
        # nearest obstacle cell (its square) or sensed moving disc whose centre bears there
        # (kept in float64 and written once: the result never depends on out's dtype).
        start = 9 + 4 * m
        free[:] = obs_radius
        if rays:
            _ray_ranges(
                x,
                y,
                theta,
                cells[i],
                min(cell_count[i], cells.shape[1]),
                cell_half,
                moving_position[i],
                moving_radius[i],
                moving_mask[i],
                robot_radius,
                free,
            )
        else:
            for k in range(min(cell_count[i], cells.shape[1])):
                cx, cy = cells[i, k, 0], cells[i, k, 1]
                gx = max(abs(x - cx) - cell_half, 0.0)
                gy = max(abs(y - cy) - cell_half, 0.0)
                gap = np.hypot(gx, gy) - robot_radius
                dx, dy = cx - x, cy - y
                q = int((np.arctan2(-s * dx + c * dy, c * dx + s * dy) + np.pi) / width) % sectors
                free[q] = min(free[q], gap)
            for k in range(moving_mask.shape[1]):
                if not moving_mask[i, k]:
                    break
                dx, dy = moving_position[i, k, 0] - x, moving_position[i, k, 1] - y
                gap = np.hypot(dx, dy) - moving_radius[i, k] - robot_radius
                q = int((np.arctan2(-s * dx + c * dy, c * dx + s * dy) + np.pi) / width) % sectors
                free[q] = min(free[q], gap)
        for q in range(sectors):
            out[i, start + q] = free[q] / obs_radius
        start += sectors
        for k in range(min(obs_robots, nearby_index.shape[1])):
            if nearby_index[i, k] < 0:
                break
            dx, dy = nearby_poses[i, k, 0] - x, nearby_poses[i, k, 1] - y
            base = start + 3 * k
            out[i, base] = (c * dx + s * dy) / sensing_radius
            out[i, base + 1] = (-s * dx + c * dy) / sensing_radius
            out[i, base + 2] = 1.0
        start += 3 * obs_robots
        for k in range(obs_moving):
            if not moving_mask[i, k]:
                break
            dx, dy = moving_position[i, k, 0] - x, moving_position[i, k, 1] - y
            vx, vy = moving_velocity[i, k, 0], moving_velocity[i, k, 1]
            base = start + 6 * k
            out[i, base] = (c * dx + s * dy) / sensing_radius
            out[i, base + 1] = (-s * dx + c * dy) / sensing_radius
            out[i, base + 2] = (c * vx + s * vy) / bound[0]
            out[i, base + 3] = (-s * vx + c * vy) / bound[0]
            out[i, base + 4] = moving_radius[i, k] / sensing_radius
            out[i, base + 5] = 1.0
        start += 6 * obs_moving
        if obs_ages:
            for k in range(m):
                out[i, start + k] = ages[i, k] / AGE_SCALE
        d = out.shape[1]
        out[i, d - 3] = role[i, 0]
        out[i, d - 2] = role[i, 1]
        out[i, d - 1] = role[i, 2]
        for q in range(d):
            out[i, q] = min(max(out[i, q], low[q]), high[q])
