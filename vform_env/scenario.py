"""The :class:`Scenario` type: everything that defines one episode's world and task.

A scenario is plain, frozen data — a map, the leader's path, the formation to fly and the
default noise — with a content hash, so that two evaluations can prove they ran the same
task. The reference's *timing* depends on the formation (outer followers limit the speed in
curves), so it is computed by :meth:`Scenario.reference` for the formation actually flown.

**The end pose is fitted** (:mod:`vform_env.goal_fit`): where a slot of the V at the goal
would lie within ``r_obs`` of an obstacle cell, the V's end pose is turned
(up to 90 deg) and / or moved back along the path (up to one V length), the smallest change
first, so that every slot is free — otherwise the episode could never end. The path itself
stays as planned; :meth:`Scenario.reference` ends where the fit says, and
:attr:`Scenario.goal_fit` (:meth:`Scenario.fit_for` for another V) says which slots moved
and by how much. A scenario whose V fits nowhere is refused at construction.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from vform_env.config import EnvConfig, scaled_spacing
from vform_env.goal_fit import GoalFit, fit_goal, leader_path
from vform_env.gridmap import GridMap
from vform_env.moving import MovingObstacle
from vform_env.trajectory import ReferenceTrajectory, time_parameterize
from vform_model.formation import FormationSpec
from vform_model.validation import is_real, require

__all__ = ["Scenario"]

# The reference follows the path resampled every this many map units (times length_scale),
# and accelerates along it at most this much [map units / s^2] (times length_scale).
_REFERENCE_SPACING = 0.1
_REFERENCE_ACCEL = 0.5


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
        length_scale: The length scale the task is made for (``vform_env.config``'s
            *Length scale*: robot size, speeds, radii and spacing of the paper's setup times
            this); the env uses it unless its own ``length_scale`` option is given. 1 for
            the paper's units. The reference's resampling step and acceleration limit scale
            with it, and so does the default ``r_obs`` of the end-pose fit.
        goal_heading: The heading the V should end facing [deg, counter-clockwise from +x],
            or ``None`` for the path's own final direction. The end-pose fit searches
            around it; the reference ends with a turn in place to it.
        goal_fit: (A property, not an argument.) The end-pose fit of :attr:`flown_formation`
            at the env's default ``r_obs`` (:meth:`fit_for`), computed at construction.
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
    length_scale: float = 1.0
    goal_heading: float | None = None
    # Fits by (formation, r_obs), the scenario's own computed at construction.
    _fits: dict = field(init=False, repr=False)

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
        scale = self.length_scale
        require(
            f"scenario {self.name!r}: length_scale",
            is_real(scale) and 1e-6 <= scale <= 1e6,
            "a number in [1e-6, 1e6]",
            scale,
        )
        object.__setattr__(self, "length_scale", float(scale))
        moving = tuple(self.moving_obstacles)
        for index, obstacle in enumerate(moving):
            if not isinstance(obstacle, MovingObstacle):
                raise ValueError(
                    f"scenario {self.name!r}: moving_obstacles[{index}] must be a MovingObstacle "
                    f"(vform_env.moving.parse_moving builds them from dicts), "
                    f"got {type(obstacle).__name__}"
                )
        object.__setattr__(self, "moving_obstacles", moving)
        heading = self.goal_heading
        if heading is not None:
            require(
                f"scenario {self.name!r}: goal_heading",
                is_real(heading) and abs(heading) <= 1e6,
                "None or a finite number of degrees",
                heading,
            )
            object.__setattr__(self, "goal_heading", float(heading))
        object.__setattr__(self, "_fits", {})
        # Last: a V that can never settle at the goal is refused before any episode.
        self.fit_for()

    def __getstate__(self) -> dict:
        # The fits are rebuilt on load rather than trusted from the pickle.
        return {k: v for k, v in self.__dict__.items() if k != "_fits"}

    def __setstate__(self, state: dict) -> None:
        for key, value in state.items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "_fits", {})

    @property
    def goal_fit(self) -> GoalFit:
        """The end-pose fit of the V this scenario flies by default (:attr:`flown_formation`,
        :meth:`fit_for`)."""
        return self.fit_for()

    @property
    def flown_formation(self) -> FormationSpec:
        """The V an env flies on this scenario without formation options: :attr:`formation`,
        its spacing times ``length_scale`` where it is the paper's default spacing (the
        env's rule, ``vform_env.config``'s *Length scale*)."""
        spacing = scaled_spacing(self.formation.spacing, self.length_scale)
        if spacing != self.formation.spacing:
            return dataclasses.replace(self.formation, spacing=spacing)
        return self.formation

    def default_obstacle_radius(self) -> float:
        """``r_obs`` of the env's defaults at this scenario's ``length_scale`` [map units]."""
        return EnvConfig(length_scale=self.length_scale).obstacle_radius

    def fit_for(
        self, formation: FormationSpec | None = None, obstacle_radius: float | None = None
    ) -> GoalFit:
        """Where ``formation`` ends on this scenario (:mod:`vform_env.goal_fit`'s rule).

        Args:
            formation: The V flown (default: :attr:`flown_formation`).
            obstacle_radius: ``r_obs`` its slots must keep from obstacle cells [map units]
                (default: :meth:`default_obstacle_radius`).

        Raises:
            ValueError: No end pose within the fit's limits frees every slot.
        """
        formation = formation or self.flown_formation
        radius = self.default_obstacle_radius() if obstacle_radius is None else obstacle_radius
        require(
            f"scenario {self.name!r}: obstacle_radius",
            is_real(radius) and radius >= 0,
            "a finite number >= 0",
            radius,
        )
        key = (formation, float(radius))
        if key not in self._fits:
            self._fits[key] = fit_goal(
                self.grid,
                self.path,
                formation,
                float(radius),
                _REFERENCE_SPACING * self.length_scale,
                self.goal_heading,
                self.name,
            )
        return self._fits[key]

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
        """``(2,)`` the leader's goal position: the end of the path, moved back along it
        where the end-pose fit of :attr:`formation` shifted it."""
        return np.array(self.goal_fit.end_pose[:2])

    def reference(
        self,
        formation: FormationSpec | None = None,
        v_max: float = 1.0,
        w_max: float = np.pi / 4,
        obstacle_radius: float | None = None,
    ) -> ReferenceTrajectory:
        """The leader's reference, timed so that ``formation`` can keep up, ending at the end
        pose fitted for it (:meth:`fit_for`).

        Args:
            formation: The V actually flown (default: :attr:`flown_formation`).
            v_max: Speed bound of each robot [map units / s].
            w_max: Yaw-rate bound [rad / s].
            obstacle_radius: ``r_obs`` of the end-pose fit [map units] (default:
                :meth:`default_obstacle_radius`).

        Raises:
            ValueError: ``formation`` fits nowhere at the goal.
        """
        formation = formation or self.flown_formation
        fit = self.fit_for(formation, obstacle_radius)
        built = formation.build()
        followers = np.flatnonzero(built.parent >= 0)
        return time_parameterize(
            leader_path(self.path, fit.shift, _REFERENCE_SPACING * self.length_scale),
            nominal_speed=self.nominal_speed,
            max_speed=v_max,
            max_yaw_rate=w_max,
            max_accel=_REFERENCE_ACCEL * self.length_scale,
            follower_offsets=built.offsets[followers],
            final_heading=fit.final_heading,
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
        if self.length_scale != 1.0:  # likewise
            meta["length_scale"] = self.length_scale
        if self.goal_heading is not None:  # likewise
            meta["goal_heading"] = self.goal_heading
        if self.goal_fit.changed:  # likewise: only a V that had to be moved
            meta["goal_fit"] = self.goal_fit.hash_meta()
        digest.update(json.dumps(meta, sort_keys=True).encode())
        return digest.hexdigest()
