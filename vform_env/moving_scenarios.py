"""Scenario families with moving obstacles, built on the static ones (the ``hard`` suite's).

Each builder takes a built :class:`~vform_env.scenario.Scenario` and its seed and returns it
with seeded moving obstacles (:mod:`vform_env.moving`); :mod:`vform_env.scenarios` registers
them under their own names. Speeds are at most half the robots' top speed along an axis
(``v_max`` = 1 by default, so <= 0.5 map units / s): fast enough that a formation must give
way, slow enough that it can.

* ``crossing`` — people (discs of radius 0.4-0.5) walking back and forth *across* the
  reference path at seeded points along it, each along the path's normal as far as free
  space goes (at most 9 map units each way), with seeded speeds and start delays;
* ``patrol`` — for the corridor: two guards pacing across its mouths, one pacing along the
  passage off its centre line;
* ``wander`` — discs looping through seeded free waypoints all over the map.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from vform_env.gridmap import GridMap
from vform_env.moving import MovingObstacle
from vform_env.scenario import Scenario

__all__ = ["with_crossings", "with_patrols", "with_wanderers"]

# Half the default v_max: the fastest a moving obstacle of these families goes [map units / s].
TOP_SPEED = 0.5
# Moving discs keep this far from static obstacle cells at their waypoints [map units].
_WALL_CLEARANCE = 1.0


def _free_reach(grid: GridMap, point: np.ndarray, direction: np.ndarray, limit: float) -> float:
    """How far from ``point`` along ``direction`` a disc stays clear of occupied cells."""
    reach = 0.0
    for step in np.arange(0.25, limit + 1e-9, 0.25):
        probe = point + step * direction
        if (
            not grid.contains(probe[None])[0]
            or grid.clearance(probe[None], 0.0)[0] < _WALL_CLEARANCE
        ):
            break
        reach = step
    return reach


def _segment_free(grid: GridMap, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a disc can travel from ``a`` to ``b`` clear of occupied cells."""
    samples = np.linspace(a, b, max(2, int(np.hypot(*(b - a)) / 0.25) + 1))
    return bool(np.all(grid.clearance(samples, 0.0) >= _WALL_CLEARANCE))


def with_crossings(scenario: Scenario, seed: int, count: int = 5) -> Scenario:
    """``scenario`` with ``count`` people crossing its path (module docstring)."""
    rng = np.random.default_rng([seed, 7001])
    path = scenario.path
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))))
    tangent = np.gradient(path, axis=0)
    people = []
    # Crossing points where a person has room to cross: at least 3 map units of free space
    # on both sides of the path (not where an extra obstacle sits on it).
    for _ in range(1000):
        if len(people) == count:
            break
        k = int(np.searchsorted(arc, rng.uniform(0.12, 0.88) * arc[-1]))
        tx, ty = tangent[k] / np.hypot(*tangent[k])
        normal = np.array([-ty, tx])
        left = _free_reach(scenario.grid, path[k], normal, 9.0)
        right = _free_reach(scenario.grid, path[k], -normal, 9.0)
        if min(left, right) < 3.0:
            continue
        ends = [path[k] + left * normal, path[k] - right * normal]
        if rng.random() < 0.5:
            ends.reverse()
        people.append(
            MovingObstacle(
                radius=float(rng.uniform(0.4, 0.5)),
                speed=float(rng.uniform(0.3, TOP_SPEED)),
                waypoints=np.round(ends, 3),
                mode="bounce",
                start_delay=float(np.round(rng.uniform(0.0, 20.0), 2)),
            )
        )
    return replace(scenario.with_moving(people), name=f"{scenario.name}-crossing")


def with_patrols(scenario: Scenario, seed: int) -> Scenario:
    """The corridor with two guards across its mouths and one along it (module docstring).

    Made for :func:`vform_env.scenarios` ``corridor`` (passage rows 20-28, columns 30-60).
    """
    rng = np.random.default_rng([seed, 7002])
    speeds = rng.uniform(0.3, TOP_SPEED, 3)
    delays = np.round(rng.uniform(0.0, 15.0, 3), 2)
    guards = [
        MovingObstacle(0.5, float(speeds[0]), [[25.0, 12.0], [25.0, 37.0]], "bounce", delays[0]),
        MovingObstacle(0.5, float(speeds[1]), [[65.0, 37.0], [65.0, 12.0]], "bounce", delays[1]),
        MovingObstacle(0.4, float(speeds[2]), [[58.0, 22.5], [32.0, 22.5]], "bounce", delays[2]),
    ]
    return replace(scenario.with_moving(guards), name=f"{scenario.name}-patrol")


def with_wanderers(scenario: Scenario, seed: int, count: int = 5) -> Scenario:
    """``scenario`` with ``count`` discs looping through seeded free waypoints."""
    rng = np.random.default_rng([seed, 7003])
    xmin, xmax, ymin, ymax = scenario.grid.extent
    start, goal = scenario.path[0], scenario.path[-1]
    wanderers = []
    while len(wanderers) < count:
        points = []
        while len(points) < 4:
            p = rng.uniform([xmin + 2, ymin + 2], [xmax - 2, ymax - 2])
            # Clear of walls, and not on the formation's start or goal.
            free = scenario.grid.clearance(p[None], 0.0)[0] >= _WALL_CLEARANCE + 0.5
            clear = not points or _segment_free(scenario.grid, points[-1], p)
            if len(points) == 3:
                clear = clear and _segment_free(scenario.grid, p, points[0])
            if free and clear and min(np.hypot(*(p - start)), np.hypot(*(p - goal))) > 10.0:
                points.append(np.round(p, 3))
        wanderers.append(
            MovingObstacle(
                radius=float(rng.uniform(0.4, 0.7)),
                speed=float(rng.uniform(0.2, TOP_SPEED)),
                waypoints=np.array(points),
                mode="loop",
                start_delay=float(np.round(rng.uniform(0.0, 10.0), 2)),
            )
        )
    return replace(scenario.with_moving(wanderers), name=f"{scenario.name}-moving")
