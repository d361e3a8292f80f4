"""Built-in scenarios and the registry that names them.

``get_scenario(name, seed=None)`` builds a registered scenario; ``names()`` lists them.
Every builder is a small pure function of its seed, so a (name, seed) pair always yields the
same :class:`~vform_env.scenario.Scenario` (checked by its content hash).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vform_env.gridmap import GridMap
from vform_env.scenario import Scenario

__all__ = ["get_scenario", "names", "register"]

Builder = Callable[[int], Scenario]


def _open(seed: int) -> Scenario:
    """No obstacles: a straight run, then a wide left curve and a right curve."""
    grid = GridMap(np.zeros((60, 100), dtype=bool))
    waypoints = np.array([[8.0, 20.0], [40.0, 20.0], [60.0, 35.0], [80.0, 35.0], [92.0, 25.0]])
    return Scenario.from_waypoints(grid, waypoints, name="open", seed=seed)


def _cluttered(seed: int) -> Scenario:
    """A fixed 100x60 map with blocks on both sides of an S-shaped route."""
    grid = np.zeros((60, 100), dtype=bool)
    blocks = [
        (0, 20, 12, 26),
        (30, 22, 44, 28),
        (48, 40, 60, 46),
        (14, 52, 26, 58),
        (40, 70, 52, 76),
        (0, 84, 12, 90),
        (24, 86, 30, 100),
    ]
    for row0, col0, row1, col1 in blocks:
        grid[row0:row1, col0:col1] = True
    waypoints = np.array(
        [[6.0, 22.0], [36.0, 22.0], [50.0, 36.0], [64.0, 36.0], [80.0, 22.0], [94.0, 18.0]]
    )
    return Scenario.from_waypoints(GridMap(grid), waypoints, name="cluttered", seed=seed)


def _registry() -> dict[str, Builder]:
    return {"open": _open, "cluttered": _cluttered}


_BUILDERS: dict[str, Builder] = _registry()


def names() -> list[str]:
    """Registered scenario names."""
    return sorted(_BUILDERS)


def register(name: str, builder: Builder) -> None:
    """Adds a scenario builder ``seed -> Scenario`` under ``name`` (which must be new)."""
    if name in _BUILDERS:
        raise ValueError(f"scenario {name!r} is already registered")
    _BUILDERS[name] = builder


def get_scenario(name: str, seed: int | None = None) -> Scenario:
    """Builds the registered scenario ``name`` for ``seed`` (default 0)."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; registered: {', '.join(names())}")
    return _BUILDERS[name](0 if seed is None else int(seed))
