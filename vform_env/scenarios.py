"""Built-in scenarios, the registry that names them, and user maps.

``get_scenario(name, seed=None, formation=None)`` builds a registered scenario and
``names()`` lists them. Every builder is a pure function of its seed and the formation to
fly, so a (name, seed) pair always gives the same :class:`~vform_env.scenario.Scenario` —
checked by its content hash in the frozen suites (:mod:`vform_env.suites`).

Families:

* ``paper`` — the paper's experiment (section 4.1.1, Figure 2): a cluttered 100x70 map, the
  leader's path planned by A* + CHOMP, then four extra obstacles of different sizes and
  shapes dropped on or right next to that path, so the formation must avoid what its
  reference runs into;
* ``open`` — no obstacles: a straight run, a left and a right curve; the map grows with the
  formation, so any number of robots fits;
* ``corridor`` — a walled passage narrower than the V with its safety margins, so the
  formation must squeeze through;
* ``forest`` — seeded random blocks; the path is planned through them;
* ``maze`` — walls with alternating gaps, forcing sharp turns;
* ``cluttered`` — a small fixed map with a hand-drawn S route (no planner), quick for tests;
* ``field`` — seeded random blocks on a map that grows with the formation (like ``open``),
  so a V of any size starts on the map and meets clutter: the ``hard`` suite's 21-robot V.

With moving obstacles (:mod:`vform_env.moving_scenarios`, speeds up to half ``v_max``):

* ``paper-crossing`` — ``paper`` with people walking back and forth across the path;
* ``corridor-patrol`` — ``corridor`` with guards pacing across its mouths and along it;
* ``forest-moving`` — ``forest`` with discs looping through it;
* ``warehouse`` — a generated 30 x 15 m depot at 0.05 m per cell (racks, narrow picking
  aisles, wide main and cross aisles, pillars) at its own ``length_scale`` 0.25
  (:mod:`vform_env.warehouse`);
* ``warehouse-people`` — ``warehouse`` with people walking along and across the aisles.

``from_grid(grid, start, goal)`` plans a scenario on any user map (``GridMap`` or a path to
``.npy`` / PNG / ROS YAML, see :meth:`GridMap.load`), at any ``length_scale``, optionally
ending with the V facing ``goal_heading``.

Every scenario's end pose is fitted to its map for the V it flies
(:mod:`vform_env.goal_fit`): a V whose slots at the goal would be blocked ends turned or a
little earlier along its path instead (``Scenario.goal_fit`` says how).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np

from vform_env.gridmap import MAX_MAP_CELLS, GridMap
from vform_env.moving_scenarios import with_crossings, with_patrols, with_wanderers
from vform_env.planning import (
    PAPER_CLEARANCE,
    PLANNING_CLEARANCE,
    ChompConfig,
    NoPathError,
    plan_path,
)
from vform_env.scenario import Scenario
from vform_env.trajectory import resample_polyline
from vform_env.warehouse import warehouse, with_people
from vform_model.formation import FormationSpec
from vform_model.validation import check_keys, is_int, is_real, require

__all__ = [
    "MAX_PATH_POINTS",
    "PAPER_CLEARANCE",
    "PLANNING_CLEARANCE",
    "from_grid",
    "get_scenario",
    "names",
]

Builder = Callable[[int, FormationSpec], Scenario]
# The Scenario fields from_grid passes through; it sets the others itself.
_FROM_GRID_FIELDS = ("nominal_speed", "noise", "seed", "extra_obstacles", "moving_obstacles")
# The default cruise speed of a user map's reference at length_scale 1 [map units / s]
# (Scenario's own default, times length_scale).
_NOMINAL_SPEED = 0.5
_PATH_STEP = 0.1  # [paper units]: a planned path is sampled every 0.1 length_scale
MAX_PATH_POINTS = 10**5
"""Most points a planned path may be sampled into (``from_grid``): a path of 10^4 lengths of
the paper's (40 paper paths), whose reference at the default speed takes 2 x 10^5 control
steps; more is refused before planning, as a length scale far too small for its map."""


def from_grid(
    grid: GridMap | np.ndarray | str | Path,
    start: tuple[float, float],
    goal: tuple[float, float],
    name: str = "custom",
    clearance: float | None = None,
    formation: FormationSpec | None = None,
    goal_heading: float | None = None,
    length_scale: float = 1.0,
    **scenario_fields,
) -> Scenario:
    """A scenario on a user map: the leader's path from ``start`` to ``goal`` by A* + CHOMP.

    The V's end pose is fitted to the map (:mod:`vform_env.goal_fit`): if a slot at the goal
    would be blocked, the V ends turned and / or a little earlier along the path
    (``scenario.goal_fit`` says which slots moved and by how much).

    Args:
        grid: A :class:`GridMap`, a bool array, or a map file path.
        start: Leader start position [map units].
        goal: Leader goal position [map units].
        name: Scenario name.
        clearance: Distance the path keeps from obstacle cells [map units]; ``None``:
            :data:`PLANNING_CLEARANCE` times ``length_scale``.
        formation: The V (default :class:`FormationSpec`; its spacing is not scaled here).
        goal_heading: The heading the V should end facing [deg, counter-clockwise from +x];
            ``None``: the path's own final direction.
        length_scale: The scenario's ``length_scale`` (the paper's setup times this); the
            default clearance, the path's resampling step and the default ``nominal_speed``
            scale with it.
        **scenario_fields: Other :class:`Scenario` fields (``nominal_speed``, ``noise``,
            ``seed``, ``extra_obstacles``, ``moving_obstacles``).

    Raises:
        ValueError: Start or goal outside the map or in an obstacle (the message says which),
            an unknown keyword, a bad ``length_scale`` or ``goal_heading``, or a V that fits
            nowhere at the goal.
        MapFormatError: ``grid`` is a map file that cannot be loaded (the message names it).
        NoPathError: No path at this clearance.
    """
    check_keys("Scenario field", _FROM_GRID_FIELDS, scenario_fields)
    require(
        f"scenario {name!r}: length_scale",
        is_real(length_scale) and 1e-6 <= length_scale <= 1e6,
        "a number in [1e-6, 1e6]",
        length_scale,
    )
    if clearance is None:
        clearance = PLANNING_CLEARANCE * length_scale
    if isinstance(grid, str | Path):
        grid = GridMap.load(grid)
    elif not isinstance(grid, GridMap):
        grid = GridMap(np.asarray(grid))
    _check_path_points(name, start, goal, length_scale)
    try:
        # Smoothed as the paper's map is, in paper units (CHOMP's settings are in cells).
        chomp = ChompConfig().in_paper_units(length_scale / grid.resolution)
        planned = plan_path(grid, start, goal, clearance, chomp)
    except ValueError as exc:  # NoPathError included: same class, the scenario named
        raise type(exc)(f"scenario {name!r}: {exc}") from exc
    scenario_fields.setdefault("nominal_speed", _NOMINAL_SPEED * length_scale)
    return Scenario(
        name=name,
        grid=grid,
        path=resample_polyline(planned.smooth, _PATH_STEP * length_scale),
        formation=formation or FormationSpec(),
        raw_path=planned.astar.points,
        length_scale=length_scale,
        goal_heading=goal_heading,
        **scenario_fields,
    )


def _check_path_points(name: str, start, goal, length_scale: float) -> None:
    """Refuses, before any planning, a path that would be sampled into more than
    :data:`MAX_PATH_POINTS` points: the path is smoothed and then sampled every ``0.1 S``
    (and tabulated every control step at a speed of ``0.5 S``), so a length scale far
    below the map's own (``--scale 1e-6`` on a map in metres) would plan for hours."""
    try:
        straight = math.dist(tuple(map(float, start)), tuple(map(float, goal)))
    except (TypeError, ValueError):
        return  # not two points: the planner's own checks name what is wrong
    points = straight / (_PATH_STEP * length_scale)
    if points > MAX_PATH_POINTS:
        raise ValueError(
            f"scenario {name!r}: at length_scale {length_scale:g} the path from start to goal "
            f"(at least {straight:g} map units) would be sampled into {points:.3g} points, "
            f"more than {MAX_PATH_POINTS:g} (one every {_PATH_STEP} x length_scale); is the "
            "scale right? It is the robot radius / 0.3, in map units"
        )


def _block_map(
    shape: tuple[int, int], blocks: list[tuple[int, int, int, int]], walled: bool = False
) -> np.ndarray:
    """An occupancy grid with ``(row0, col0, row1, col1)`` blocks, optionally walled in."""
    grid = np.zeros(shape, dtype=bool)
    if walled:
        grid[0, :] = grid[-1, :] = True
        grid[:, 0] = grid[:, -1] = True
    for row0, col0, row1, col1 in blocks:
        grid[row0:row1, col0:col1] = True
    return grid


def _paper(seed: int, formation: FormationSpec) -> Scenario:
    """Figure 2 in spirit: clutter, an A* + CHOMP path, four extra obstacles on/near it."""
    clutter = [
        (0, 22, 30, 28),
        (42, 22, 70, 28),  # a wall with a gap the path must find
        (20, 44, 48, 50),  # a central block to walk around
        (0, 64, 20, 70),
        (34, 62, 44, 74),
        (54, 80, 70, 86),
        (12, 84, 26, 90),
        (56, 6, 70, 14),
        (8, 40, 12, 58),
    ]
    base = GridMap(_block_map((70, 100), clutter, walled=True))
    start, goal = (12.0, 14.0), (94.0, 60.0)
    planned = plan_path(base, start, goal, PAPER_CLEARANCE)
    path = resample_polyline(planned.smooth, 0.1)
    # The four extra obstacles: (fraction of arc length, lateral shift of the centre from
    # the path to its left [map units], height, width [cells]) — a square on the path, a bar
    # beside it, an L-shaped pair, and a large block overlapping one edge of the path.
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))))
    tangent = np.gradient(path, axis=0)
    extras = []
    specs = [
        (0.18, 0.8, 2, 2),
        (0.42, 1.8, 1, 4),
        (0.62, -1.0, 3, 1),
        (0.62, -2.0, 1, 3),
        (0.74, -1.2, 3, 3),
    ]
    for fraction, lateral, height, width in specs:
        k = int(np.searchsorted(arc, fraction * arc[-1]))
        tx, ty = tangent[k] / np.hypot(*tangent[k])
        cx, cy = path[k] + lateral * np.array([-ty, tx])
        row0, col0 = int(np.floor(cy - height / 2)), int(np.floor(cx - width / 2))
        extras.append((row0, col0, row0 + height, col0 + width))
    cells = np.array(
        [(r, c) for r0, c0, r1, c1 in extras for r in range(r0, r1) for c in range(c0, c1)]
    )
    return Scenario(
        name="paper",
        formation=formation,
        grid=base.with_cells(cells),
        path=path,
        raw_path=planned.astar.points,
        extra_obstacles=tuple(extras),
        seed=seed,
    )


def _margin(name: str, formation: FormationSpec, shape: tuple[int, int]) -> int:
    """Cells to add on every side of a ``shape`` map so that ``formation`` fits at its start,
    refusing a V so wide that the map would pass the size limit (before allocating it)."""
    margin = int(np.ceil(np.abs(formation.build().offsets).max()))
    rows, cols = shape[0] + 2 * margin, shape[1] + 2 * margin
    if rows * cols > MAX_MAP_CELLS:
        raise ValueError(
            f"scenario {name!r}: a V this wide (spacing {formation.spacing}) needs a "
            f"{rows} x {cols} map, over the map size limit of {MAX_MAP_CELLS:,} cells"
        )
    return margin


def _field(seed: int, formation: FormationSpec) -> Scenario:
    """Seeded blocks between a start and a goal area, the map grown by the V's size."""
    margin = _margin("field", formation, (90, 140))
    for attempt in range(100):
        rng = np.random.default_rng([seed, 9100, attempt])
        grid = np.zeros((90 + 2 * margin, 140 + 2 * margin), dtype=bool)
        for _ in range(26):
            h, w = rng.integers(2, 7, size=2)
            row = margin + rng.integers(0, 90 - h)
            col = margin + rng.integers(30, 110 - w)
            grid[row : row + h, col : col + w] = True
        try:
            return from_grid(
                grid,
                (margin + 12.0, margin + 45.0),
                (margin + 128.0, margin + 45.0),
                name="field",
                seed=seed,
                formation=formation,
            )
        except NoPathError:
            continue
    raise RuntimeError(f"field seed {seed}: no passable map in 100 attempts")


def _open(seed: int, formation: FormationSpec) -> Scenario:
    """No obstacles: a straight run, then a wide left curve and a right curve.

    The 100x60 map gains a margin of the V's size on every side, so the whole formation
    starts and stays inside it for any number of robots.
    """
    margin = _margin("open", formation, (60, 100))
    shape = (60 + 2 * margin, 100 + 2 * margin)
    grid = GridMap(np.zeros(shape, dtype=bool))
    waypoints = np.array([[8.0, 20.0], [40.0, 20.0], [60.0, 35.0], [80.0, 35.0], [92.0, 25.0]])
    return Scenario.from_waypoints(
        grid, waypoints + margin, name="open", seed=seed, formation=formation
    )


def _corridor(seed: int, formation: FormationSpec) -> Scenario:
    """A 9-cell-wide walled passage: narrower than the V plus its barrier margins."""
    grid = np.zeros((50, 90), dtype=bool)
    grid[:20, 30:60] = True
    grid[29:, 30:60] = True  # free rows 20..28: 9 cells
    waypoints = np.array([[6.0, 24.5], [84.0, 24.5]])
    return Scenario.from_waypoints(
        GridMap(grid), waypoints, name="corridor", seed=seed, formation=formation
    )


def _forest(seed: int, formation: FormationSpec) -> Scenario:
    """Seeded random blocks on a 90x60 map, path planned through them."""
    for attempt in range(100):
        rng = np.random.default_rng([seed, attempt])
        grid = np.zeros((60, 90), dtype=bool)
        for _ in range(22):
            h, w = rng.integers(2, 6, size=2)
            row, col = rng.integers(0, 60 - h), rng.integers(12, 78 - w)
            grid[row : row + h, col : col + w] = True
        try:
            return from_grid(
                grid, (6.0, 30.0), (84.0, 30.0), name="forest", seed=seed, formation=formation
            )
        except NoPathError:
            continue
    raise RuntimeError(f"forest seed {seed}: no passable map in 100 attempts")


def _maze(seed: int, formation: FormationSpec) -> Scenario:
    """Three walls with gaps on alternating sides: a zig-zag route."""
    grid = _block_map((60, 100), [(0, 26, 42, 29), (18, 50, 60, 53), (0, 74, 42, 77)], walled=True)
    return from_grid(grid, (8.0, 12.0), (92.0, 48.0), name="maze", seed=seed, formation=formation)


def _cluttered(seed: int, formation: FormationSpec) -> Scenario:
    """A fixed 100x60 map with blocks on both sides of a hand-drawn S route."""
    blocks = [
        (0, 20, 12, 26),
        (30, 22, 44, 28),
        (48, 40, 60, 46),
        (14, 52, 26, 58),
        (40, 70, 52, 76),
        (0, 84, 12, 90),
        (24, 86, 30, 100),
    ]
    grid = _block_map((60, 100), blocks)
    waypoints = np.array(
        [[6.0, 22.0], [36.0, 22.0], [50.0, 36.0], [64.0, 36.0], [80.0, 22.0], [94.0, 18.0]]
    )
    return Scenario.from_waypoints(
        GridMap(grid), waypoints, name="cluttered", seed=seed, formation=formation
    )


# Immutable: a registry that user code could extend at run time would be global state, lost
# in worker processes. Bring your own task as a Scenario object instead.
_BUILDERS: Mapping[str, Builder] = MappingProxyType(
    {
        "paper": _paper,
        "open": _open,
        "corridor": _corridor,
        "forest": _forest,
        "maze": _maze,
        "cluttered": _cluttered,
        "field": _field,
        "paper-crossing": lambda seed, formation: with_crossings(_paper(seed, formation), seed),
        "corridor-patrol": lambda seed, formation: with_patrols(_corridor(seed, formation), seed),
        "forest-moving": lambda seed, formation: with_wanderers(_forest(seed, formation), seed),
        "warehouse": warehouse,
        "warehouse-people": lambda seed, formation: with_people(warehouse(seed, formation), seed),
    }
)


def names() -> list[str]:
    """Registered scenario names."""
    return sorted(_BUILDERS)


def get_scenario(
    name: str, seed: int | None = None, formation: FormationSpec | None = None
) -> Scenario:
    """Builds the registered scenario ``name``.

    Args:
        name: A name from :func:`names`.
        seed: Build seed (default 0); only procedural maps (``forest``) depend on it.
        formation: The V to fly (default :class:`FormationSpec`); ``open`` sizes its map
            to it.
    """
    if not isinstance(name, str) or name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; registered: {', '.join(names())}")
    seed = 0 if seed is None else seed
    # Seeds seed numpy generators, which need non-negative ints; 1.5 or "3" is a mistake.
    require(f"scenario {name!r}: seed", is_int(seed) and seed >= 0, "an int >= 0", seed)
    if formation is not None and not isinstance(formation, FormationSpec):
        raise ValueError(
            f"scenario {name!r}: formation must be a FormationSpec, got {type(formation).__name__}"
        )
    return _BUILDERS[name](int(seed), formation or FormationSpec())
