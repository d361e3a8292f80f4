"""The ``warehouse`` family: a generated depot of racks, aisles and pillars, in metres.

A 30 x 15 m hall at 0.05 m per cell (600 x 300 cells, the size of the ROS ``map_server``
depot of issue 15), flown at :data:`LENGTH_SCALE` = 0.25: robots of radius 0.075 m in a V of
spacing 0.5 m (about 1.4 m wide for five robots) at up to 0.25 m/s, barriers at 0.625 and
1 m — the paper's setup at a quarter of its size (``vform_env.config``, *Length scale*).

Layout, every number drawn from the seed (``numpy`` generator ``[seed, 15001, attempt]``):

* walls 0.2 m thick all round;
* a loading bay at each end, 5.5 m deep, with a line of three pillars near its outer wall;
* between the bays, racks: shelves 0.9-1.2 m deep running along ``y``, 0.9-1.4 m picking
  aisles between them, 1.0-1.4 m perimeter aisles along the walls, some shelves cut by a
  1.0-1.3 m passage;
* the wide aisles the V drives: a cross-aisle along ``y`` near the middle and one main
  aisle along ``x`` in each half, 3.6-4.0 m wide, the two main aisles 3-5.4 m apart in
  ``y``, so the route from bay to bay is an S with two right-angle turns;
* structural pillars (0.3-0.4 m squares) on a ~4 m column grid among the racks, left out
  of the wide aisles;
* the start in the left bay, the goal in the right one.

The leader's path is planned (A* + CHOMP) for the whole V, like ``paper``'s: clearance
``PAPER_CLEARANCE * S`` = 1.25 m (the barrier's ``r_obs`` plus the five-robot V's
half-width), falling back to the user-map ``PLANNING_CLEARANCE * S`` = 0.75 m. Picking and
perimeter aisles (at most 1.4 m) are narrower than twice either, so the path always takes
the wide aisles, and those are wide enough (3.6 m >= 2 x (0.71 + 1)) that a five-robot V on
their centre line keeps ``r_safe`` (1 m) from the shelves.

With people (:func:`with_people`, the ``hard`` suite's ``warehouse-people``): discs of
radius 0.2-0.3 m walking at 0.075-0.125 m/s (at most half the scaled ``v_max``), bouncing
along and across the aisles the path takes, never through a shelf.

This module does not import :mod:`vform_env.scenarios` (only the map, the planner, the
env's config and the scenario type), so that the registry there can import it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from vform_env.config import EnvConfig, scaled_spacing
from vform_env.gridmap import GridMap
from vform_env.moving import MovingObstacle
from vform_env.planning import (
    PAPER_CLEARANCE,
    PLANNING_CLEARANCE,
    ChompConfig,
    astar,
    chomp,
    raw_polyline,
)
from vform_env.scenario import Scenario
from vform_env.trajectory import resample_polyline
from vform_model.formation import FormationSpec

__all__ = ["HALL", "LENGTH_SCALE", "RESOLUTION", "warehouse", "with_people"]

# The paper's setup at a quarter of its size (module docstring).
LENGTH_SCALE = 0.25
# Cell size [m per cell], a common ROS map resolution.
RESOLUTION = 0.05
# Width (x) and depth (y) of the hall [m].
HALL = (30.0, 15.0)
# The planning clearances in paper units, scaled by LENGTH_SCALE: the same numbers as
# The env's defaults at this scale: robot_radius (0.075 m) and r_obs (0.625 m).
_ENV = EnvConfig(length_scale=LENGTH_SCALE)
# Cruise speed of the reference, the scenarios' default in paper units [units / s].
_NOMINAL_SPEED = 0.5
_WALL = 0.2
_BAY = 5.5
_ATTEMPTS = 20
# CHOMP works in cells; these are its defaults in the paper's cells (1 unit) converted to
# this map's (S / RESOLUTION = 5 cells a paper unit), so the path is smoothed as the paper's
# is, in paper units, rather than five times more sharply. 100 iterations instead of 400:
# the path moves less than 1 cm after them, and the build stays well under 0.5 s.
_CELLS = LENGTH_SCALE / RESOLUTION
_CHOMP = ChompConfig().in_paper_units(_CELLS, max_iterations=100)


def _box(grid: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    """Occupies the cells of the rectangle ``[x0, x1) x [y0, y1)`` [m]."""
    c0, c1 = (round(v / RESOLUTION) for v in (x0, x1))
    r0, r1 = (round(v / RESOLUTION) for v in (y0, y1))
    grid[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = True


def _shelves(
    grid: np.ndarray, rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float
) -> None:
    """Fills the block ``[x0, x1] x [y0, y1]`` [m] with shelves along ``y`` and picking
    aisles between them; ``y0`` / ``y1`` faces are set back by up to 0.3 m at random, and a
    long shelf may be cut by a narrow passage."""
    x = x0
    while True:
        depth = rng.uniform(0.9, 1.2)
        if x + depth > x1:
            break
        bottom, top = y0 + rng.uniform(0.0, 0.3), y1 - rng.uniform(0.0, 0.3)
        if top - bottom >= 4.0 and rng.random() < 0.4:
            gap = rng.uniform(1.0, 1.3)
            cut = rng.uniform(bottom + 1.2, top - 1.2 - gap)
            _box(grid, x, bottom, x + depth, cut)
            _box(grid, x, cut + gap, x + depth, top)
        elif top - bottom >= 0.8:
            _box(grid, x, bottom, x + depth, top)
        x += depth + rng.uniform(0.9, 1.4)


def _layout(rng: np.random.Generator) -> np.ndarray:
    """The hall's occupancy (module docstring)."""
    width, depth = HALL
    grid = np.zeros((round(depth / RESOLUTION), round(width / RESOLUTION)), dtype=bool)
    for box in ((0, 0, width, _WALL), (0, depth - _WALL, width, depth)):
        _box(grid, *box)
    _box(grid, 0, 0, _WALL, depth)
    _box(grid, width - _WALL, 0, width, depth)
    racks = (_BAY, width - _BAY)
    cross_x, cross_w = rng.uniform(14.0, 16.0), rng.uniform(3.6, 4.0)
    # One main aisle per half, one low and one high (which is which drawn): an S route.
    low, high = rng.uniform(4.8, 6.0), rng.uniform(9.0, 10.2)
    mains = (low, high) if rng.random() < 0.5 else (high, low)
    halves = ((racks[0], cross_x - cross_w / 2), (cross_x + cross_w / 2, racks[1]))
    aisles = [(cross_x - cross_w / 2, _WALL, cross_x + cross_w / 2, depth - _WALL)]
    for (x0, x1), centre in zip(halves, mains, strict=True):
        aisle_w = rng.uniform(3.6, 4.0)
        a0, a1 = centre - aisle_w / 2, centre + aisle_w / 2
        _shelves(grid, rng, x0, x1, _WALL + rng.uniform(1.0, 1.4), a0)
        _shelves(grid, rng, x0, x1, a1, depth - _WALL - rng.uniform(1.0, 1.4))
        # The main aisle runs on through the bay to the wall.
        aisles.append((0.0 if x0 == racks[0] else x0, a0, width if x1 == racks[1] else x1, a1))
    # Pillars: a line in each bay near its outer wall, and a column grid among the racks
    # where it keeps 0.4 m off the wide aisles ``(x0, y0, x1, y1)``.
    pillars = []
    for wall_x in (rng.uniform(1.3, 1.7), width - rng.uniform(1.3, 1.7)):
        pillars += [(wall_x, y + rng.uniform(-0.5, 0.5)) for y in (3.75, 7.5, 11.25)]
    step = rng.uniform(3.6, 4.4)
    for x in np.arange(racks[0] + step, racks[1], step):
        pillars += [(x + rng.uniform(-0.2, 0.2), y + rng.uniform(-0.3, 0.3)) for y in (5.0, 10.0)]
    for x, y in pillars:
        half = rng.uniform(0.15, 0.2)
        near_aisle = any(
            x + half > a[0] - 0.4
            and x - half < a[2] + 0.4
            and y + half > a[1] - 0.4
            and y - half < a[3] + 0.4
            for a in aisles
        )
        in_bay = x < racks[0] or x > racks[1]
        if in_bay or not near_aisle:
            _box(grid, x - half, y - half, x + half, y + half)
    return grid


def _flown(formation: FormationSpec) -> FormationSpec:
    """``formation`` with the paper's spacing read as the paper's, i.e. scaled (the env's
    rule, ``vform_env.config`` *Length scale*); any other spacing is in metres."""
    return replace(formation, spacing=scaled_spacing(formation.spacing, LENGTH_SCALE))


def _end_slots(formation: FormationSpec, path: np.ndarray) -> np.ndarray:
    """``(2N, 2)`` the V's slots with its leader at the path's start, facing along the path's
    first 0.25 m, then at its goal, facing along its last 0.25 m."""
    built = formation.build()
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))))
    k = min(int(np.searchsorted(arc, 0.25)), len(path) - 1)
    j = max(int(np.searchsorted(arc, arc[-1] - 0.25)) - 1, 0)
    poses = []
    for at, (a, b) in ((path[0], (path[0], path[k])), (path[-1], (path[j], path[-1]))):
        heading = np.arctan2(b[1] - a[1], b[0] - a[0])
        poses.append(built.slot_poses(np.array([*at, heading]))[:, :2])
    return np.vstack(poses)


def _margin(grid: GridMap, slots: np.ndarray) -> float:
    """The least gap from a robot on any of ``slots`` to an occupied cell [m], -inf off the
    map."""
    if not np.all(grid.contains(slots)):
        return -np.inf
    return float(grid.clearance(slots, _ENV.robot_radius).min())


def _draw(seed: int, attempt: int):
    """``(grid, start, goal, A* path, clearance)`` of one draw, ``None`` without a path."""
    rng = np.random.default_rng([seed, 15001, attempt])
    grid = GridMap(_layout(rng), RESOLUTION)
    width, _ = HALL
    start = (rng.uniform(3.3, 4.1), rng.uniform(2.5, 12.5))
    goal = (width - rng.uniform(3.3, 4.1), rng.uniform(2.5, 12.5))
    for clearance in (PAPER_CLEARANCE * LENGTH_SCALE, PLANNING_CLEARANCE * LENGTH_SCALE):
        try:
            return grid, start, goal, astar(grid, start, goal, clearance), clearance
        except ValueError:  # NoPathError, or an end in the inflated zone
            continue
    return None


def warehouse(seed: int, formation: FormationSpec) -> Scenario:
    """The ``warehouse`` scenario of ``seed`` for ``formation`` (module docstring).

    Draws are tried in turn; the first whose path exists and whose V keeps the scaled
    ``r_obs`` (0.625 m) from every occupied cell in all its slots at the start and at the
    goal is kept. After ``_ATTEMPTS`` draws without one (a V too wide for the bays), the
    first whose slots merely clear the robots' radius (and whose end pose the scenario's
    fit, :mod:`vform_env.goal_fit`, can place) is taken. The slots are screened on the A*
    path (cheap) before the path is smoothed, then checked again on the smooth one.

    Raises:
        ValueError: No draw in ``2 * _ATTEMPTS`` with a path and free start and goal slots
            (a V far too wide for the bays: 15 robots at 0.5 m, for some seeds).
    """
    flown = _flown(formation)
    # A slot keeps r_obs from the shelves: its robot keeps r_obs less its radius.
    wanted = _ENV.obstacle_radius - _ENV.robot_radius
    loose = []
    for attempt in range(2 * _ATTEMPTS):
        if attempt >= _ATTEMPTS and loose:
            break
        draw = _draw(seed, attempt)
        if draw is None:
            continue
        grid, start, goal, cells, clearance = draw
        margin = _margin(grid, _end_slots(flown, raw_polyline(cells, start, goal)))
        if margin >= wanted:
            scenario = _scenario(seed, flown, draw)
            if _margin(grid, _end_slots(flown, scenario.path)) >= wanted:
                return scenario
        elif margin > 0:
            loose.append(draw)
    for draw in loose:
        try:  # the end-pose fit (vform_env.goal_fit) may find no room for this V either
            scenario = _scenario(seed, flown, draw)
        except ValueError:
            continue
        if _margin(draw[0], _end_slots(flown, scenario.path)) > 0:
            return scenario
    raise ValueError(
        f"scenario 'warehouse' seed {seed}: no draw in {2 * _ATTEMPTS} has room in its bays "
        f"for a V of {flown.num_robots} robots at spacing {flown.spacing:g} m"
    )


def _scenario(seed: int, formation: FormationSpec, draw) -> Scenario:
    """The scenario of a draw: its A* path smoothed by CHOMP."""
    grid, start, goal, cells, clearance = draw
    smooth = chomp(grid, raw_polyline(cells, start, goal), clearance, _CHOMP)
    return Scenario(
        name="warehouse",
        grid=grid,
        path=resample_polyline(smooth, 0.1 * LENGTH_SCALE),
        formation=formation,
        nominal_speed=_NOMINAL_SPEED * LENGTH_SCALE,
        seed=seed,
        raw_path=cells.points,
        length_scale=LENGTH_SCALE,
    )


# -- people ----------------------------------------------------------------------------
# People, in paper units (scaled by the scenario's length scale): radius, speed (at most
# half v_max = 1), the gap they keep to shelves, how far from the V's start and goal they
# stay, the farthest each walks either way from its seeded point, and the shortest walk.
_PERSON_RADIUS = (0.8, 1.2)
_PERSON_SPEED = (0.3, 0.5)
_SHELF_GAP = 0.4
_KEEP_OUT = 6.0
_REACH = (13.0, 19.0)
_MIN_WALK = 6.0


def _clear(grid: GridMap, a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Whether a disc keeps ``gap`` from every occupied cell all along ``a`` -> ``b``."""
    count = max(2, int(np.hypot(*(b - a)) / grid.resolution) + 1)
    samples = np.linspace(a, b, count)
    return bool(np.all(grid.contains(samples)) and np.all(grid.clearance(samples) >= gap))


def _reach(grid: GridMap, point: np.ndarray, direction: np.ndarray, gap: float, limit: float):
    """How far from ``point`` along ``direction`` a disc keeps ``gap`` from the shelves."""
    steps = np.arange(grid.resolution, limit + 1e-9, grid.resolution)
    probes = point + steps[:, None] * direction
    ok = grid.contains(probes)
    ok[ok] = grid.clearance(probes[ok]) >= gap
    blocked = np.flatnonzero(~ok)
    free = blocked[0] if len(blocked) else len(steps)
    return float(steps[free - 1]) if free else 0.0


def _segment_distance(a: np.ndarray, b: np.ndarray, point: np.ndarray) -> float:
    """Distance from ``point`` to the segment ``a`` -> ``b``."""
    ab = b - a
    u = np.clip(np.dot(point - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.hypot(*(a + u * ab - point)))


def with_people(scenario: Scenario, seed: int, count: int = 6) -> Scenario:
    """``scenario`` with ``count`` people walking the aisles its path takes.

    Each walks back and forth (``bounce``) along a straight stretch of aisle through a
    seeded point near the path: about half along the aisle the path follows there (off its
    centre line, towards or away from the V), the others across it (out of a picking aisle,
    across the main aisle, into the one opposite). Every stretch keeps the person's radius
    plus a gap from every occupied cell and stays clear of the V's start and goal; lengths
    are in paper units times ``scenario.length_scale``.
    """
    scale = scenario.length_scale
    grid, path = scenario.grid, scenario.path
    rng = np.random.default_rng([seed, 15002])
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))))
    tangent = np.gradient(path, axis=0)
    ends = (path[0], path[-1])
    people = []
    for _ in range(2000):
        if len(people) == count:
            break
        radius = rng.uniform(*_PERSON_RADIUS) * scale
        gap = radius + _SHELF_GAP * scale
        k = int(np.searchsorted(arc, rng.uniform(0.1, 0.9) * arc[-1]))
        # The aisle's axis there (the path's dominant direction), or the one across it.
        along = int(abs(tangent[k][1]) > abs(tangent[k][0]))
        axis, side = np.eye(2)[[along, 1 - along] if rng.random() < 0.5 else [1 - along, along]]
        centre = path[k] + rng.uniform(-3.0, 3.0) * scale * side
        if not grid.contains(centre[None])[0] or grid.clearance(centre[None])[0] < gap:
            continue
        limit = rng.uniform(*_REACH) * scale
        a = centre - _reach(grid, centre, -axis, gap, limit) * axis
        b = centre + _reach(grid, centre, axis, gap, limit) * axis
        keep_out = _KEEP_OUT * scale
        if (
            np.hypot(*(b - a)) < _MIN_WALK * scale
            or min(_segment_distance(a, b, end) for end in ends) < keep_out
            or not _clear(grid, a, b, gap)
        ):
            continue
        waypoints = [a, b] if rng.random() < 0.5 else [b, a]
        people.append(
            MovingObstacle(
                radius=float(np.round(radius, 4)),
                speed=float(np.round(rng.uniform(*_PERSON_SPEED) * scale, 4)),
                waypoints=np.round(waypoints, 3),
                mode="bounce",
                start_delay=float(np.round(rng.uniform(0.0, 20.0), 2)),
            )
        )
    return replace(scenario.with_moving(people), name=f"{scenario.name}-people")
