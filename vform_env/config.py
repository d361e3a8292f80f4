"""Environment settings: one frozen dataclass, every field documented with its unit.

Unknown keys are errors (:meth:`EnvConfig.from_overrides`), and every value is checked when
the config is built, so a typo or a negative spacing fails at construction, never deep in a
run. ``None`` in a scenario-backed field means "use the scenario's value".
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["EnvConfig"]


@dataclass(frozen=True)
class EnvConfig:
    """Settings of :class:`vform_env.env.VFormationEnv`.

    Attributes:
        num_robots: Robots in the V, leader included (``>= 2``); ``None``: the scenario's.
        spacing: Distance between consecutive robots of a branch [map units]; ``None``: the
            scenario's.
        half_angle_deg: Angle of each branch to the leader's backward axis [deg]; ``None``:
            the scenario's.
        leader_index: Index of the physical leader; ``None``: the scenario's (by default the
            middle robot).
        max_steps: Control steps before truncation; ``None``: the reference's duration plus
            ``extra_time``.
        extra_time: Time allowed after the reference ends when ``max_steps`` is ``None`` [s].
        noise: Whether observations and infos carry Gaussian measurement noise; ``None``: the
            scenario's (on in every built-in scenario, as in the paper).
        sigma_pos: Position noise standard deviation (paper Table 1) [map units].
        sigma_theta_deg: Heading noise standard deviation (paper Table 1) [deg].
        dt: Control period ``Ts`` [s].
        physics_substeps: pymunk steps per control period.
        robot_radius: Radius of each robot's disc [map units].
        v_max: Bound on ``|vx|`` and ``|vy|``, the action box [map units / s].
        w_max: Bound on ``|w|``, the action box [rad / s].
        obs_obstacles: Nearest obstacle cells in each observation (padded and masked).
        obs_radius: Obstacle cells farther than this are left out of observations [map units].
        local_obstacles: Nearest obstacle cells in ``infos[agent]["obstacles"]`` (the
            controller's ``K_near``).
        local_radius: Search radius for ``infos[agent]["obstacles"]`` (``r_filter``) [map units].
        reference_horizon: Steps of the leader's reference in ``infos[agent]["reference"]``.
        sensing_radius: Other robots within this distance of a robot's measured position are
            listed in ``infos[agent]["nearby"]`` (what an onboard range sensor would see,
            independent of the communication topology) [map units].
        goal_tolerance: The leader must be this close to the goal to terminate [map units].
        slot_tolerance: Every follower must be this close to its slot to terminate [map units].
        formation: Reward weight of the formation term (squared distance to the target).
        consensus: Reward weight of the consensus term (distance and heading mismatch with
            topology neighbours).
        obstacle: Reward weight of the obstacle term (capped log barrier).
        effort: Reward weight of the control-effort term (``|v|^2``).
        collision: Reward weight of the collision term (new contacts this step).
        barrier_inner: Distance to an obstacle cell centre where the reward's barrier caps
            (``r_obs``) [map units].
        barrier_outer: Distance beyond which the reward's barrier is zero (``r_safe``)
            [map units].
    """

    num_robots: int | None = None
    spacing: float | None = None
    half_angle_deg: float | None = None
    leader_index: int | None = None
    max_steps: int | None = None
    extra_time: float = 30.0
    noise: bool | None = None
    sigma_pos: float = 0.01
    sigma_theta_deg: float = 0.1
    dt: float = 0.1
    physics_substeps: int = 4
    robot_radius: float = 0.3
    v_max: float = 1.0
    w_max: float = math.pi / 4
    obs_obstacles: int = 8
    obs_radius: float = 6.0
    local_obstacles: int = 60
    local_radius: float = 6.0
    reference_horizon: int = 5
    sensing_radius: float = 3.0
    goal_tolerance: float = 0.5
    slot_tolerance: float = 0.5
    formation: float = 1.0
    consensus: float = 0.5
    obstacle: float = 0.1
    effort: float = 0.01
    collision: float = 10.0
    barrier_inner: float = 2.5
    barrier_outer: float = 4.0

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, requirement: str) -> None:
            if not ok:
                raise ValueError(f"{name} must be {requirement}, got {getattr(self, name)!r}")

        def is_int(value: Any) -> bool:
            return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)

        def is_real(value: Any) -> bool:
            return (
                isinstance(value, int | float | np.integer | np.floating)
                and not isinstance(value, bool | np.bool_)
                and math.isfinite(value)
            )

        optional_int = {"num_robots": 2, "leader_index": 0, "max_steps": 1}
        for name, low in optional_int.items():
            value = getattr(self, name)
            check(
                name, value is None or (is_int(value) and value >= low), f"None or an int >= {low}"
            )
        for name in ("spacing", "half_angle_deg"):
            value = getattr(self, name)
            check(name, value is None or (is_real(value) and value > 0), "None or > 0")
        check(
            "noise",
            self.noise is None or isinstance(self.noise, bool | np.bool_),
            "None, True or False",
        )
        positive = (
            "sensing_radius",
            "dt",
            "robot_radius",
            "v_max",
            "w_max",
            "obs_radius",
            "local_radius",
            "goal_tolerance",
            "slot_tolerance",
            "barrier_inner",
        )
        for name in positive:
            check(name, is_real(getattr(self, name)) and getattr(self, name) > 0, "> 0")
        non_negative = (
            "extra_time",
            "sigma_pos",
            "sigma_theta_deg",
            "formation",
            "consensus",
            "obstacle",
            "effort",
            "collision",
        )
        for name in non_negative:
            check(name, is_real(getattr(self, name)) and getattr(self, name) >= 0, ">= 0")
        for name in ("physics_substeps", "reference_horizon"):
            check(name, is_int(getattr(self, name)) and getattr(self, name) >= 1, "an int >= 1")
        for name in ("obs_obstacles", "local_obstacles"):
            check(name, is_int(getattr(self, name)) and getattr(self, name) >= 0, "an int >= 0")
        check(
            "barrier_outer",
            is_real(self.barrier_outer) and self.barrier_outer > self.barrier_inner,
            f"> barrier_inner ({self.barrier_inner})",
        )
        check("half_angle_deg", self.half_angle_deg is None or self.half_angle_deg <= 90, "<= 90")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_overrides(cls, overrides: dict[str, Any]) -> EnvConfig:
        """Builds a config from keyword overrides, rejecting unknown keys."""
        unknown = sorted(set(overrides) - set(cls.field_names()))
        if unknown:
            raise ValueError(
                f"unknown env option(s) {unknown}; valid options: {', '.join(cls.field_names())}"
            )
        return cls(**overrides)
