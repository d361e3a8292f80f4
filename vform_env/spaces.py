"""The env's spaces: actions, observations (finite bounds, entry by entry) and the state.

What each bound is and why is the table in :mod:`vform_env.env`; this module computes them
once per env from its config, formation and map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from vform_env.config import MAX_COMM_DELAY, EnvConfig
from vform_env.gridmap import GridMap
from vform_env.observation import AGE_SCALE, OBS_SPAN
from vform_model.formation import Formation

__all__ = ["EnvSpaces", "build_spaces", "observation_bounds", "observation_bounds_v2"]


@dataclass(frozen=True, eq=False)
class EnvSpaces:
    """The spaces of one env, and the float64 bounds its kernels clip to.

    Attributes:
        action: ``Box([-v_max, -v_max, -w_max], [v_max, v_max, w_max])``, float32.
        observation: The observation Box, float32.
        state: The state Box ``(6 N,)``, float32.
        arena: ``(xmin, xmax, ymin, ymax)``: the map's extent grown on every side by the
            formation's span plus its spacing, the state's position bounds [map units].
        action_low: ``(3,)`` float64 of the action box.
        action_high: ``(3,)``.
        observation_low: ``(D,)`` the observation bounds (float32 values) as float64.
        observation_high: ``(D,)``.
    """

    action: spaces.Box
    observation: spaces.Box
    state: spaces.Box
    arena: tuple[float, float, float, float]
    action_low: np.ndarray
    action_high: np.ndarray
    observation_low: np.ndarray
    observation_high: np.ndarray


def build_spaces(
    config: EnvConfig, formation: Formation, spacing: float, grid: GridMap, max_neighbours: int
) -> EnvSpaces:
    """The spaces of an env flying ``formation`` on ``grid``.

    The observation space depends on ``config`` and the topology's neighbour slots only,
    not on the map or the reference: envs of a suite, on different maps, share it. The
    state space holds absolute positions, so it is the map's (grown to the arena).

    Args:
        config: The env's settings.
        formation: The V flown.
        spacing: Its spacing [map units].
        grid: The map.
        max_neighbours: Neighbour slots M (:class:`vform_env.agents.AgentTopology`).
    """
    f, n = formation, formation.num_robots
    bound = np.array([config.v_max, config.v_max, config.w_max], dtype=np.float32)
    action = spaces.Box(-bound, bound, dtype=np.float32)
    if config.observation == "v2":
        low, high = observation_bounds_v2(
            max_neighbours,
            config.obs_sectors,
            config.obs_robots,
            config.obs_moving,
            config.obs_ages,
        )
    else:
        low, high = observation_bounds(
            max_neighbours,
            config.obs_obstacles,
            config.v_max,
            config.w_max,
            # A follower's target moves at its parent's command, whose norm the box bounds by
            # sqrt(2) v_max; the leader's at the reference's speed, timed to at most v_max.
            math.sqrt(2) * config.v_max,
            config.w_max,
            config.obs_reach,
            config.obs_radius,
            config.obs_moving,
            config.obs_ages,
        )
    xmin, xmax, ymin, ymax = grid.extent
    pad = float(np.hypot(*f.offsets.T).max()) + spacing
    x0, x1, y0, y1 = arena = (xmin - pad, xmax + pad, ymin - pad, ymax + pad)
    # float32 bounds (rounded from the arena's): a position clipped to the arena rounds to
    # a float32 within them, rounding being monotonic.
    state = spaces.Box(
        np.tile(np.float32([x0, y0, -np.pi]), 2 * n),
        np.tile(np.float32([x1, y1, np.pi]), 2 * n),
        dtype=np.float32,
    )
    return EnvSpaces(
        action=action,
        observation=spaces.Box(low, high, dtype=np.float32),
        state=state,
        arena=arena,
        action_low=-bound.astype(float),
        action_high=bound.astype(float),
        observation_low=low.astype(float),
        observation_high=high.astype(float),
    )


def observation_bounds(
    max_neighbours: int,
    obs_obstacles: int,
    v_max: float,
    w_max: float,
    motion_speed: float,
    motion_rate: float,
    reach: float,
    obs_radius: float,
    obs_moving: int = 0,
    obs_ages: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 bounds of the observation vector (table: :mod:`vform_env.env`).

    Args:
        max_neighbours: Neighbour slots M.
        obs_obstacles: Obstacle slots.
        v_max: Command bound on ``|vx|``, ``|vy|`` [map units / s].
        w_max: Command bound on ``|w|`` [rad / s].
        motion_speed: Bound on each body-frame component of the target's motion
            [map units / s].
        motion_rate: Bound on the target's turn rate [rad / s].
        reach: Bound on each component of the error to the target and of a neighbour's
            relative position [map units].
        obs_radius: Obstacle cells are within this radius [map units].
        obs_moving: Moving-obstacle slots ``[dx, dy, vx, vy, radius, mask]``: positions,
            velocities and radii capped at ``reach`` (map units, map units / s).
        obs_ages: Whether M neighbour message ages follow, in ``[-1, MAX_COMM_DELAY]``
            [steps].
    """
    pi = np.pi
    high = [v_max, v_max, w_max, reach, reach, pi, motion_speed, motion_speed, motion_rate]
    high += [reach, reach, pi, 1.0] * max_neighbours
    high += [obs_radius, obs_radius, 1.0] * obs_obstacles
    high += [reach, reach, reach, reach, reach, 1.0] * obs_moving
    ages = len(high)
    high += [float(MAX_COMM_DELAY)] * (max_neighbours if obs_ages else 0)
    high += [1.0, 1.0, 1.0]  # is_leader, branch, layer / max_layer
    low = [-v for v in high]
    masks = [9 + 4 * k + 3 for k in range(max_neighbours)]
    masks += [9 + 4 * max_neighbours + 3 * k + 2 for k in range(obs_obstacles)]
    start = 9 + 4 * max_neighbours + 3 * obs_obstacles
    masks += [start + 6 * k + q for k in range(obs_moving) for q in (4, 5)]  # radius, mask
    for q in (*masks, len(low) - 3, len(low) - 1):  # masks, is_leader, layer: from 0
        low[q] = 0.0
    for q in range(ages, len(low) - 3):  # ages: -1 is "nothing received yet"
        low[q] = -1.0
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)


# v2's bound on a moving obstacle's entries, in sensing radii and v_max: a disc within the
# sensing radius (its centre up to a radius beyond), moving at up to the bound given.
_MOVING_SPAN = 4.0


def observation_bounds_v2(
    max_neighbours: int, sectors: int, robots: int, obs_moving: int = 0, obs_ages: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 bounds of the v2 observation vector (normalised entries; table:
    :mod:`vform_env.env`).

    Args:
        max_neighbours: Neighbour slots M.
        sectors: Free-range sectors S, each in ``[0, 1]``.
        robots: Range-sensor robot slots R, ``[dx, dy]`` in ``[-1, 1]`` and a mask.
        obs_moving: Moving-obstacle slots ``[dx, dy, vx, vy, radius, mask]``.
        obs_ages: Whether M neighbour message ages follow, in ``[-0.01, 1]``.
    """
    span, root2 = OBS_SPAN, math.sqrt(2)
    high = [1.0, 1.0, 1.0, span, span, 1.0, root2, root2, 1.0]
    high += [span, span, 1.0, 1.0] * max_neighbours
    high += [1.0] * sectors
    high += [1.0, 1.0, 1.0] * robots
    for _ in range(obs_moving):
        high += [_MOVING_SPAN] * 5 + [1.0]
    ages = len(high)
    high += [1.0] * (max_neighbours if obs_ages else 0)
    high += [1.0, 1.0, 1.0]  # is_leader, branch, layer / max_layer
    low = [-v for v in high]
    m = max_neighbours
    zero_low = [9 + 4 * k + 3 for k in range(m)]
    zero_low += [9 + 4 * m + q for q in range(sectors)]
    start = 9 + 4 * m + sectors
    zero_low += [start + 3 * k + 2 for k in range(robots)]
    start += 3 * robots
    zero_low += [start + 6 * k + q for k in range(obs_moving) for q in (4, 5)]
    for q in (*zero_low, len(low) - 3, len(low) - 1):  # masks, ranges, radii, is_leader, layer
        low[q] = 0.0
    for q in range(ages, len(low) - 3):  # ages: -1 step is "nothing received yet"
        low[q] = -1.0 / AGE_SCALE
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)
