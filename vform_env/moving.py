"""Moving obstacles: discs that travel along waypoint paths, declared in data or a file.

A :class:`MovingObstacle` is a disc (a person, another vehicle) of a given radius moving at a
constant speed along straight segments through its waypoints, starting after a delay:

* ``bounce`` — to the last waypoint and back, for ever;
* ``loop`` — to the last waypoint, straight back to the first, and round again;
* ``once`` — to the last waypoint, where it stays.

Its centre is a pure function of time (:class:`MovingSet.state`), so an episode is
deterministic, a run folder can store the centres it had, and anything (the env's physics,
its sensor, the metrics) evaluates the same positions. In the env they are pymunk kinematic
bodies that really collide with the robots (:mod:`vform_env.world`); what a robot senses of
them is in its ``infos`` (:mod:`vform_env.env`).

A file (``vform run --moving FILE``, :func:`load_moving`) is YAML or JSON::

    moving_obstacles:
      - {radius: 0.8, speed: 0.6, waypoints: [[60, 20], [60, 80]], mode: bounce}
      - {radius: 0.5, speed: 0.4, waypoints: [[10, 5], [30, 5], [30, 25]], mode: loop,
         start_delay: 5.0}

A bare list (without the ``moving_obstacles`` key) is accepted too.
"""

from __future__ import annotations

import json
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
import yaml

from vform_model.validation import check_keys, is_real, require, shown

__all__ = ["MODES", "MovingObstacle", "MovingSet", "load_moving", "parse_moving"]

MODES = ("bounce", "loop", "once")
# A file of more would be a mistake (each is a pymunk body and a sensing candidate per robot).
MAX_MOVING = 10_000
MAX_RADIUS = 1e6
"""The largest disc [map units]: far past any map, and finite enough to draw."""
MAX_FILE_BYTES = 16 * 2**20
"""The largest moving-obstacle file read (10,000 obstacles are about 2 MB of YAML)."""
MAX_ALIASES = 1_000
MAX_DEPTH = 32
"""YAML aliases and nesting a moving-obstacle file may hold (its natural depth is 4)."""


def _check_coordinates(waypoints: Any) -> None:
    """Every coordinate a real number: strings and booleans are not (numpy would take
    ``'1'`` and ``True`` for numbers)."""
    if isinstance(waypoints, np.ndarray):
        if waypoints.dtype.kind not in "fiu":
            raise ValueError(f"waypoints must hold numbers, got dtype {waypoints.dtype}")
        return
    if not isinstance(waypoints, list | tuple):
        raise ValueError(f"waypoints must be a list of [x, y] pairs, got {shown(waypoints)}")
    for k, point in enumerate(waypoints):
        if not isinstance(point, list | tuple | np.ndarray) or not all(is_real(c) for c in point):
            raise ValueError(f"waypoints[{k}] must be [x, y] of numbers, got {shown(point)}")


_FIELDS = ("radius", "speed", "waypoints", "mode", "start_delay")


@dataclass(frozen=True, eq=False)
class MovingObstacle:
    """One disc moving along a waypoint path.

    Attributes:
        radius: Disc radius [map units], > 0.
        speed: Speed along the path [map units / s], >= 0 (0: it stands still at the first
            waypoint).
        waypoints: ``(K >= 1, 2)`` the path's corners [map units]; one waypoint: it stands.
        mode: ``"bounce"``, ``"loop"`` or ``"once"`` (module docstring).
        start_delay: Time it waits at the first waypoint before moving [s], >= 0.
    """

    radius: float
    speed: float
    waypoints: np.ndarray
    mode: str = "bounce"
    start_delay: float = 0.0

    def __post_init__(self) -> None:
        require("radius", is_real(self.radius) and self.radius > 0, "finite and > 0", self.radius)
        require("speed", is_real(self.speed) and self.speed >= 0, "finite and >= 0", self.speed)
        require(
            "start_delay",
            is_real(self.start_delay) and self.start_delay >= 0,
            "finite and >= 0",
            self.start_delay,
        )
        require("radius", self.radius <= MAX_RADIUS, f"<= {MAX_RADIUS:g}", self.radius)
        require(
            "mode", isinstance(self.mode, str) and self.mode in MODES, " | ".join(MODES), self.mode
        )
        _check_coordinates(self.waypoints)
        try:
            points = np.array(self.waypoints, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"waypoints must be a list of [x, y] pairs, got {self.waypoints!r}"
            ) from None
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 1:
            raise ValueError(f"waypoints must be a list of [x, y] pairs, got shape {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("waypoints must be finite numbers")
        points.setflags(write=False)
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "start_delay", float(self.start_delay))
        object.__setattr__(self, "waypoints", points)

    def as_dict(self) -> dict[str, Any]:
        """The JSON/YAML form :func:`parse_moving` reads back."""
        return {
            "radius": self.radius,
            "speed": self.speed,
            "waypoints": self.waypoints.tolist(),
            "mode": self.mode,
            "start_delay": self.start_delay,
        }


_MODE_CODE = {"bounce": 0, "loop": 1, "once": 2}


@numba.njit(cache=True)
def _state(
    t: float,
    points: np.ndarray,
    start: np.ndarray,
    count: np.ndarray,
    speed: np.ndarray,
    delay: np.ndarray,
    mode: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
) -> None:
    """Centres and velocities of every obstacle at time ``t`` (see :class:`MovingSet`)."""
    for m in range(len(count)):
        first, k = start[m], count[m]
        # The corners travelled through: a loop closes back to the first waypoint.
        corners = k + 1 if mode[m] == 1 and k > 1 else k
        length = 0.0
        for c in range(corners - 1):
            a, b = first + c, first + (c + 1) % k
            length += np.hypot(points[b, 0] - points[a, 0], points[b, 1] - points[a, 1])
        travelled = speed[m] * max(t - delay[m], 0.0)
        direction = 1.0
        if length <= 0.0 or travelled <= 0.0:
            s = 0.0
            moving = False
        elif mode[m] == 2:  # once
            s = min(travelled, length)
            moving = travelled < length
        elif mode[m] == 1:  # loop
            s = travelled % length
            moving = True
        else:  # bounce
            s = travelled % (2.0 * length)
            moving = True
            if s > length:
                s = 2.0 * length - s
                direction = -1.0
        positions[m, 0], positions[m, 1] = points[first, 0], points[first, 1]
        velocities[m, 0], velocities[m, 1] = 0.0, 0.0
        for c in range(corners - 1):
            a, b = first + c, first + (c + 1) % k
            dx, dy = points[b, 0] - points[a, 0], points[b, 1] - points[a, 1]
            seg = np.hypot(dx, dy)
            if s <= seg or c == corners - 2:
                u = 0.0 if seg <= 0.0 else min(s / seg, 1.0)
                positions[m, 0] = points[a, 0] + u * dx
                positions[m, 1] = points[a, 1] + u * dy
                if moving and seg > 0.0:
                    velocities[m, 0] = direction * speed[m] * dx / seg
                    velocities[m, 1] = direction * speed[m] * dy / seg
                break
            s -= seg


class MovingSet:
    """Every moving obstacle of a scenario, packed for a compiled state evaluation.

    Immutable once built (read-only tables), so copies of an env share it.

    Args:
        obstacles: The obstacles, in the order everything reports them (index ``m``).
    """

    def __init__(self, obstacles: Sequence[MovingObstacle]) -> None:
        self.obstacles = tuple(obstacles)
        counts = [len(o.waypoints) for o in self.obstacles]
        self.count = _read_only(np.array(counts, dtype=np.int64))
        self.start = _read_only(np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64))
        points = [o.waypoints for o in self.obstacles]
        self.points = _read_only(np.concatenate(points) if points else np.zeros((0, 2)))
        self.radius = _read_only(np.array([o.radius for o in self.obstacles], dtype=np.float64))
        self.speed = _read_only(np.array([o.speed for o in self.obstacles], dtype=np.float64))
        self.delay = _read_only(np.array([o.start_delay for o in self.obstacles], dtype=float))
        self.mode = _read_only(np.array([_MODE_CODE[o.mode] for o in self.obstacles], np.int64))

    def __len__(self) -> int:
        return len(self.obstacles)

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (M, 2), velocities (M, 2))`` of every obstacle at time ``t`` [s].

        Velocities are the path's at ``t`` (zero while waiting, after a ``once`` path ends,
        and at speed 0); at a corner, the segment just started.
        """
        m = len(self.obstacles)
        positions, velocities = np.zeros((m, 2)), np.zeros((m, 2))
        if m:
            _state(
                float(t),
                self.points,
                self.start,
                self.count,
                self.speed,
                self.delay,
                self.mode,
                positions,
                velocities,
            )
        return positions, velocities


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def parse_moving(data: Any, source: str = "moving obstacles") -> tuple[MovingObstacle, ...]:
    """Obstacles from parsed YAML/JSON: ``{"moving_obstacles": [...]}`` or a bare list.

    Raises:
        ValueError: One line naming ``source``, the obstacle's index and the field at fault.
    """
    if isinstance(data, dict):
        try:
            check_keys("top-level key", ("moving_obstacles",), data)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
        data = data.get("moving_obstacles", [])
    if not isinstance(data, list):
        raise ValueError(
            f"{source}: expected a list of obstacles (or a 'moving_obstacles' key holding one), "
            f"got {type(data).__name__}"
        )
    if len(data) > MAX_MOVING:
        raise ValueError(f"{source}: {len(data)} obstacles, at most {MAX_MOVING}")
    obstacles = []
    for index, item in enumerate(data):
        where = f"{source}: obstacle {index}"
        if not isinstance(item, dict):
            raise ValueError(f"{where}: expected a mapping of fields, got {type(item).__name__}")
        try:
            check_keys("field", _FIELDS, item)
            missing = [k for k in ("radius", "speed", "waypoints") if k not in item]
            if missing:
                raise ValueError(f"missing field {missing[0]!r}")
            obstacles.append(MovingObstacle(**item))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    return tuple(obstacles)


class _BoundedLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses more than :data:`MAX_ALIASES` aliases and nesting
    deeper than :data:`MAX_DEPTH` while it composes, before any value is built (10,000
    aliases of one obstacle would build 10,000 obstacles from a few kB)."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self._aliases = 0
        self._depth = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise yaml.YAMLError(f"more than MAX_ALIASES ({MAX_ALIASES}) aliases")
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise yaml.YAMLError(f"nested deeper than MAX_DEPTH ({MAX_DEPTH})")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def load_moving(path: str | Path) -> tuple[MovingObstacle, ...]:
    """Reads a moving-obstacle file (YAML, or JSON, which YAML reads too; see the module
    docstring).

    Raises:
        ValueError: The file is not a regular file, is larger than :data:`MAX_FILE_BYTES`,
            holds more than :data:`MAX_ALIASES` YAML aliases or nests deeper than
            :data:`MAX_DEPTH`, is not valid YAML/JSON, or an obstacle is malformed (one
            line, naming the file; checked before the values are built).
        OSError: The file cannot be read.
    """
    path = Path(path)
    info = path.stat()
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"{path}: not a regular file (a FIFO, device or folder is not read)")
    if info.st_size > MAX_FILE_BYTES:
        raise ValueError(
            f"{path}: {info.st_size:,} bytes, more than MAX_FILE_BYTES ({MAX_FILE_BYTES:,})"
        )
    with path.open("rb") as handle:
        raw = handle.read(MAX_FILE_BYTES + 1)
    if len(raw) > MAX_FILE_BYTES:
        raise ValueError(f"{path}: more than MAX_FILE_BYTES ({MAX_FILE_BYTES:,}) bytes")
    text = raw.decode("utf-8-sig", errors="replace")
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = yaml.load(text, Loader=_BoundedLoader)  # a SafeLoader: plain values only
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        message = " ".join(str(exc).split())
        raise ValueError(f"{path}: not valid {path.suffix[1:] or 'YAML'} ({message})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply for a moving-obstacle file") from None
    return parse_moving([] if data is None else data, str(path))
