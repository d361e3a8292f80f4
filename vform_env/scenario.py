"""The :class:`Scenario` type: everything that defines one episode's world and task.

A scenario is plain, frozen data — a map, the leader's path, the formation to fly and the
default noise — with a content hash, so that two evaluations can prove they ran the same
task. The reference's *timing* depends on the formation (outer followers limit the speed in
curves), so it is computed by :meth:`Scenario.reference` for the formation actually flown.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from vform_env.gridmap import GridMap
from vform_env.moving import MovingObstacle
from vform_env.trajectory import ReferenceTrajectory, resample_polyline, time_parameterize
from vform_model.formation import FormationSpec
from vform_model.validation import is_real, require

__all__ = ["Scenario"]


@dataclass(frozen=True, eq=False)
class Scenario:
    """One task: a V of robots flying from a start pose to a goal on a grid map.

    Attributes:
        name: Short identifier (registry name, or "custom").
        grid: The occupancy map the robots live in, extra obstacles included.
        path: ``(K, 2)`` the leader's path from start to goal, evenly resampled [map units].
        formation: The V to fly.
        nominal_speed: Cruise speed of the reference [map units / s].
        noise: Whether measurements are noisy by default.
        seed: Seed the scenario was generated with (0 for hand-made ones).
        raw_path: ``(K', 2)`` the unsmoothed planner path (A* cells), for plots, or ``None``.
        extra_obstacles: ``(row0, col0, row1, col1)`` cell rectangles added after planning
            (already occupied in ``grid``), for plots.
        moving_obstacles: Discs moving along waypoint paths (:mod:`vform_env.moving`),
            simulated and sensed by the env; ``()`` for none.
    """

    name: str
    grid: GridMap
    path: np.ndarray
    formation: FormationSpec = field(default_factory=FormationSpec)
    nominal_speed: float = 0.5
    noise: bool = True
    seed: int = 0
    raw_path: np.ndarray | None = None
    extra_obstacles: tuple[tuple[int, int, int, int], ...] = ()
    moving_obstacles: tuple[MovingObstacle, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.grid, GridMap):
            raise ValueError(
                f"scenario {self.name!r}: grid must be a GridMap (wrap arrays with "
                f"GridMap(occupancy)), got {type(self.grid).__name__}"
            )
        if not isinstance(self.formation, FormationSpec):
            raise ValueError(
                f"scenario {self.name!r}: formation must be a FormationSpec, "
                f"got {type(self.formation).__name__}"
            )
        try:
            path = np.asarray(self.path, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"scenario {self.name!r}: path must be (K, 2) numbers ({exc})"
            ) from exc
        if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
            raise ValueError(f"scenario {self.name!r}: path must be (K >= 2, 2), got {path.shape}")
        if not np.all(np.isfinite(path)):
            raise ValueError(f"scenario {self.name!r}: path contains NaN or inf")
        speed = self.nominal_speed
        require(
            f"scenario {self.name!r}: nominal_speed", is_real(speed) and speed > 0, "> 0", speed
        )
        outside = np.flatnonzero(~self.grid.contains(path))
        if len(outside):
            k = outside[0]
            x, y = path[k]
            label = " (the start)" if k == 0 else " (the goal)" if k == len(path) - 1 else ""
            xmin, xmax, ymin, ymax = self.grid.extent
            raise ValueError(
                f"scenario {self.name!r}: path point {k}{label} ({x:.2f}, {y:.2f}) is outside "
                f"the map (x in [{xmin}, {xmax}), y in [{ymin}, {ymax}))"
            )
        # Start and goal are checked for every constructor, not only the planner's: a goal in
        # an obstacle can never be reached, so the episode could never terminate, and a start
        # there puts the leader inside a wall. The path in between may cross obstacles (the
        # paper drops some on it: avoiding them is the task).
        for label, point in (("start", path[0]), ("goal", path[-1])):
            if self.grid.is_occupied(point):
                row, col = (int(v) for v in self.grid.world_to_cell(point))
                raise ValueError(
                    f"scenario {self.name!r}: {label} ({point[0]:.2f}, {point[1]:.2f}) is inside "
                    f"an obstacle (occupied cell row {row}, col {col})"
                )
        path = path.copy()
        path.setflags(write=False)
        object.__setattr__(self, "path", path)
        if self.raw_path is not None:
            raw = np.asarray(self.raw_path, dtype=float).copy()
            raw.setflags(write=False)
            object.__setattr__(self, "raw_path", raw)
        object.__setattr__(
            self, "extra_obstacles", tuple(tuple(int(v) for v in r) for r in self.extra_obstacles)
        )
        moving = tuple(self.moving_obstacles)
        for index, obstacle in enumerate(moving):
            if not isinstance(obstacle, MovingObstacle):
                raise ValueError(
                    f"scenario {self.name!r}: moving_obstacles[{index}] must be a MovingObstacle "
                    f"(vform_env.moving.parse_moving builds them from dicts), "
                    f"got {type(obstacle).__name__}"
                )
        object.__setattr__(self, "moving_obstacles", moving)

    def with_moving(self, obstacles) -> Scenario:
        """This scenario with ``obstacles`` added to its moving obstacles (``vform run
        --moving FILE``)."""
        return dataclasses.replace(self, moving_obstacles=self.moving_obstacles + tuple(obstacles))

    @classmethod
    def from_waypoints(
        cls,
        grid: GridMap | np.ndarray,
        waypoints: np.ndarray,
        name: str = "custom",
        spacing: float = 0.1,
        **kwargs,
    ) -> Scenario:
        """A scenario whose leader follows straight segments through ``waypoints`` ``(K, 2)``.

        Corners are rounded (see :meth:`ReferenceTrajectory.from_waypoints`); ``kwargs`` are
        the other :class:`Scenario` fields.
        """
        grid = grid if isinstance(grid, GridMap) else GridMap(np.asarray(grid))
        rounded = ReferenceTrajectory.from_waypoints(waypoints, spacing=spacing)
        return cls(name=name, grid=grid, path=rounded.poses[:, :2], **kwargs)

    @property
    def goal(self) -> np.ndarray:
        """``(2,)`` the leader's goal position."""
        return self.path[-1].copy()

    def reference(
        self, formation: FormationSpec | None = None, v_max: float = 1.0, w_max: float = np.pi / 4
    ) -> ReferenceTrajectory:
        """The leader's reference, timed so that ``formation`` can keep up.

        Args:
            formation: The V actually flown (default: the scenario's).
            v_max: Speed bound of each robot [map units / s].
            w_max: Yaw-rate bound [rad / s].
        """
        built = (formation or self.formation).build()
        followers = np.flatnonzero(built.parent >= 0)
        return time_parameterize(
            resample_polyline(self.path, 0.1),
            nominal_speed=self.nominal_speed,
            max_speed=v_max,
            max_yaw_rate=w_max,
            follower_offsets=built.offsets[followers],
        )

    def content_hash(self) -> str:
        """SHA-256 over everything that defines the task (not the name)."""
        digest = hashlib.sha256()
        digest.update(np.ascontiguousarray(self.grid.occupancy).tobytes())
        digest.update(str(self.grid.occupancy.shape).encode())
        # Rounded so that last-bit differences of the planner across machines do not matter.
        digest.update(np.ascontiguousarray(np.round(self.path, 6) + 0.0).tobytes())
        meta = {
            "resolution": self.grid.resolution,
            "origin": list(self.grid.origin),
            "formation": [
                self.formation.num_robots,
                self.formation.spacing,
                self.formation.half_angle_deg,
                self.formation.leader,
            ],
            "nominal_speed": self.nominal_speed,
            "noise": self.noise,
        }
        if self.moving_obstacles:
            # Only when there are some, so that every hash frozen before they existed holds.
            meta["moving_obstacles"] = [o.as_dict() for o in self.moving_obstacles]
        digest.update(json.dumps(meta, sort_keys=True).encode())
        return digest.hexdigest()
