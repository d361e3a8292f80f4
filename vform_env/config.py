"""Environment settings: one frozen dataclass, every field documented with its unit.

Unknown keys are errors (:meth:`EnvConfig.from_overrides`), and every value is checked when
the config is built, so a typo or a negative spacing fails at construction, never deep in a
run. ``None`` in a scenario-backed field means "use the scenario's value".

Upper limits (the ``MAX_*`` / ``MIN_DT`` constants below) keep a typo from allocating
gigabytes or stalling a step; each field's doc says which limit applies and why.

Length scale
------------
Every default is the paper's, in the paper's units: robots of radius 0.3 flying a V of
spacing 2 at up to 1 unit/s, barriers at 2.5 and 4, sensing 3, tolerances 0.5. ``length_scale
= S`` adapts that whole setup to robots ``S`` times the size, with one number: every length
and speed field left at its default is multiplied by ``S`` (:data:`SCALED_LENGTHS`,
:data:`SCALED_SPEEDS`; the V's spacing too, when the scenario's is the paper's 2), so that
time, angles and turn rates, counts (slots, substeps, the horizon) and probabilities stay
as they are, and a run on a map resampled by ``S`` is the paper's run scaled by ``S``.
Explicit values win (a field set to anything but its default is kept; one set *to* the
default is scaled like a default). Reward weights are not scaled: their terms mix squared
lengths with squared angles. The DMPC scales alike (``controllers.config.DMPCConfig``:
lengths and speeds by ``S``, weights of squared lengths by ``1 / S^2``), and the planning
clearance of user maps is ``3 S`` (``vform_env.scenarios.from_grid``). To pick ``S`` for a
robot of radius ``r`` [map units]: ``S = r / 0.3`` (a 0.09 m robot on a map in metres:
``S = 0.3``); check that the V (spacing ``2 S``, about ``2.8 S`` wide for five robots, plus
``2 x 2.5 S`` of barrier) fits the passages the path must take.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from vform_env.observation import OBS_LAYOUTS
from vform_env.rewards import REWARDS
from vform_model.formation import MAX_ROBOTS
from vform_model.validation import check_keys, is_int, is_real, require, shown

__all__ = [
    "FAILURE_MODES",
    "MAX_COMM_DELAY",
    "MAX_DT",
    "MAX_MOVING_SLOTS",
    "MAX_NEARBY",
    "MAX_OBSTACLE_SLOTS",
    "MAX_PHYSICS_SUBSTEPS",
    "MAX_REFERENCE_HORIZON",
    "MAX_ROBOTS",
    "MAX_SECTORS",
    "MAX_STEPS",
    "MIN_DT",
    "PAPER_SPACING",
    "SCALED_LENGTHS",
    "SCALED_SPEEDS",
    "EnvConfig",
    "failure_strings",
    "parse_failure",
    "scaled_spacing",
    "with_max_cycles",
]

# The reference is tabulated at every multiple of dt (3 floats x 2 tables per row), so a
# nanosecond dt would allocate terabytes; above 10 s a period is no control loop (a ms/s mix-up).
MIN_DT, MAX_DT = 1e-3, 10.0
# Each substep is a pymunk step and a row of the preallocated velocity plan.
MAX_PHYSICS_SUBSTEPS = 1000
# An evaluated episode's record keeps every step (poses, commands, rewards, solve times of
# every robot: about 2 kB a step for five robots), so 10^6 steps (28 h at dt = 0.1 s) is ~2 GB.
MAX_STEPS = 1_000_000
# Rows of the reference handed out every step (each agent's own copy: 48 (H + 1) bytes per
# robot and step, 240 MB a step at this and MAX_ROBOTS), and tabulated twice past its end.
MAX_REFERENCE_HORIZON = 1000
# Obstacle slots are buffers of (robots, slots, 2) per step and 3 floats each per observation.
MAX_OBSTACLE_SLOTS = 10_000
# Nearby slots are (robots, slots, 3) per step; no robot can see more than the others.
MAX_NEARBY = MAX_ROBOTS - 1
# Scaled by length_scale when left at their defaults (module docstring, *Length scale*).
SCALED_LENGTHS = (
    "robot_radius",
    "tracking_scale",
    "clearance_margin",
    "obs_radius",
    "obs_reach",
    "obstacle_filter_radius",
    "sensing_radius",
    "goal_tolerance",
    "slot_tolerance",
    "obstacle_radius",
    "safety_radius",
    "sigma_pos",
    "sensor_bias_pos",
)
SCALED_SPEEDS = ("v_max",)
# v2 observations' free-range sectors: one float each, a degree apiece at most.
MAX_SECTORS = 360
# Moving-obstacle slots are (robots, slots, 5) per step.
MAX_MOVING_SLOTS = 1000
# The channel keeps every message in flight: (delay + 1, robots, 3) per robot's sends.
MAX_COMM_DELAY = 1000
# ASCII digits only: a Unicode digit (robot_١) would read as a number to int() and float().
_FAILURE = re.compile(r"^(robot_[0-9]+)@([0-9.eE+-]+):([a-z_]+)$")
FAILURE_MODES = ("stop", "remove")


# The paper's V spacing [map units] (FormationSpec's default), the one length_scale scales.
PAPER_SPACING = 2.0


def scaled_spacing(spacing: float, scale: float | None) -> float:
    """The V's spacing at ``scale``: the paper's spacing times it, any other kept (the
    module docstring's *Length scale*)."""
    if scale is not None and scale != 1.0 and spacing == PAPER_SPACING:
        return spacing * scale
    return spacing


def failure_strings(value: Any) -> tuple[str, ...]:
    """``failures`` as a tuple of ``"robot_I@T:MODE"`` strings, each checked for its form.

    Accepts a tuple or list of strings, or one string of them separated by commas.

    Raises:
        ValueError: Naming the entry at fault.
    """
    if isinstance(value, str):
        parts = value.split(",")
        if value.strip() and any(not part.strip() for part in parts):
            raise ValueError(
                f"failures {shown(value)}: an empty entry (a trailing or doubled comma)"
            )
        value = [part for part in parts if part.strip()]
    if not isinstance(value, list | tuple):
        raise ValueError(f"failures must be a list of 'robot_I@T:MODE' strings, got {shown(value)}")
    out = []
    for entry in value:
        text = entry.strip() if isinstance(entry, str) else entry
        match = _FAILURE.match(text) if isinstance(text, str) else None
        if match is None:
            raise ValueError(
                f"failures entry {shown(entry)} must be 'robot_I@T:MODE', e.g. 'robot_1@40.0:stop'"
            )
        agent, time, mode = match.groups()
        try:
            seconds = float(time)
        except ValueError:
            seconds = math.nan
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(
                f"failures entry {text!r}: time must be a number >= 0 [s], got {time!r}"
            )
        if mode not in FAILURE_MODES:
            raise ValueError(
                f"failures entry {text!r}: mode must be one of {', '.join(FAILURE_MODES)}, "
                f"got {mode!r}"
            )
        out.append(text)
    agents = [entry.split("@")[0] for entry in out]
    twice = sorted({a for a in agents if agents.count(a) > 1})
    if twice:
        raise ValueError(f"failures: {twice[0]} fails more than once")
    return tuple(out)


def parse_failure(entry: str) -> tuple[int, float, str]:
    """``(robot index, time [s], mode)`` of a checked ``"robot_I@T:MODE"`` string."""
    agent, rest = entry.split("@")
    time, mode = rest.split(":")
    return int(agent[len("robot_") :]), float(time), mode


@dataclass(frozen=True)
class EnvConfig:
    """Settings of :class:`vform_env.env.VFormationEnv`.

    Attributes:
        num_robots: Robots in the V, leader included (``2 .. MAX_ROBOTS`` = 5000);
            ``None``: the scenario's.
        spacing: Distance between consecutive robots of a branch [map units]; ``None``: the
            scenario's.
        half_angle_deg: Angle of each branch to the leader's backward axis [deg]; ``None``:
            the scenario's.
        leader_index: Index of the physical leader; ``None``: the scenario's (by default the
            middle robot).
        max_steps: Control steps before truncation (``1 .. MAX_STEPS`` = 10^6: a run record
            keeps every step); ``None``: the reference's duration plus ``extra_time``.
        extra_time: Time allowed after the reference ends when ``max_steps`` is ``None``
            (at most ``MAX_STEPS * dt``) [s].
        noise: Whether observations and infos carry Gaussian measurement noise; ``None``: the
            scenario's (on in every built-in scenario, as in the paper).
        sigma_pos: Position noise standard deviation, drawn afresh for every robot and step
            when ``noise`` is on: any finite value ``>= 0``; paper Table 1 is 0.01, the
            sensor-fault conditions go to 100x that (1.0) [map units].
        sigma_theta_deg: Heading noise standard deviation, likewise: any finite value
            ``>= 0``; Table 1 is 0.1, 100x is 10 [deg].
        sensor_bias_pos: Standard deviation of a per-robot *constant* position bias (a
            sensor fault): at every reset each robot draws ``[bx, by]`` from
            ``N(0, sensor_bias_pos^2)`` (world frame), added to every position it measures
            that episode. Any finite value ``>= 0``; 0 (the default): no bias and nothing
            drawn. Applies whether or not ``noise`` is on [map units].
        sensor_bias_theta_deg: Standard deviation of the per-robot constant heading bias,
            drawn with the position bias and likewise added to every heading measured that
            episode; any finite value ``>= 0`` (0: none) [deg].
        measurement_dropout: Probability, in ``[0, 1)``, that a robot's own pose
            measurement is missing at a step, independently per robot and step (the
            first measurement of an episode, at reset, is never missing). A robot whose
            measurement is missing keeps its last measured pose; everything built from
            measured poses (its observation, ``infos`` ``pose``, obstacle cells, and what
            the others get of it as a neighbour or nearby robot) uses that held pose, and
            ``infos[agent]["measurement_age"]`` counts the steps since its last fresh
            measurement. 0 (the default): never missing, and nothing drawn.
        dt: Control period ``Ts``, in ``[MIN_DT, MAX_DT]`` = [1 ms, 10 s] (the reference is
            tabulated at every multiple of dt) [s].
        physics_substeps: pymunk steps per control period (``1 .. MAX_PHYSICS_SUBSTEPS`` =
            1000). Enough of them that no robot moves its radius in one substep:
            ``sqrt(2) v_max dt / physics_substeps < robot_radius``, or robots could tunnel
            through thin obstacles and each other.
        robot_radius: Radius of each robot's disc [map units].
        v_max: Bound on ``|vx|`` and ``|vy|``, the action box, so speeds reach
            ``sqrt(2) v_max`` [map units / s].
        w_max: Bound on ``|w|``, the action box [rad / s].
        obs_obstacles: Nearest obstacle cells in each observation (padded and masked;
            ``0 .. MAX_OBSTACLE_SLOTS`` = 10^4).
        obs_radius: Obstacle cells farther than this are left out of observations; at most
            ``obstacle_filter_radius``, the radius cells are looked up in [map units].
        obs_reach: Bound of the observations' position entries (the error to the target and
            the neighbours' relative positions, each component): larger values are clipped
            to it. Robots are not walled in, so positions have no physical bound; this one
            is independent of the map so that envs on different maps share one observation
            space (a suite's sub-envs must) and a normalised observation means the same on
            every map. The default covers the built-in maps (at most 106 x 70) short of a
            formation torn across their corners [map units].
        max_obstacles: Nearest obstacle cells in ``infos[agent]["obstacles"]`` (the
            controller's ``K_near``; ``0 .. MAX_OBSTACLE_SLOTS``).
        obstacle_filter_radius: Search radius for ``infos[agent]["obstacles"]`` (``r_filter``;
            the controller's field of the same name) [map units].
        reference_horizon: Steps of the leader's reference in ``infos[agent]["reference"]``
            (``1 .. MAX_REFERENCE_HORIZON`` = 1000).
        sensing_radius: Other robots within this distance of a robot's measured position are
            listed in ``infos[agent]["nearby_index"]`` (what an onboard range sensor would
            see, independent of the communication topology) [map units].
        max_nearby: Most robots the range sensor reports: the nearest ``max_nearby`` of
            those within ``sensing_radius`` (``0 .. MAX_NEARBY`` = 4999). The infos'
            ``nearby_*`` entries have ``K = min(max_nearby, N - 1)`` slots, padded and
            masked (a fixed shape any client can stack); the default 8 reports everyone in
            range for up to 9 robots.
        max_moving: Moving obstacles in ``infos[agent]["moving_*"]``: the nearest
            ``max_moving`` of those whose disc comes within ``sensing_radius`` of the robot's
            measured position, padded and masked (``0 .. MAX_MOVING_SLOTS`` = 1000).
        obs_moving: Moving-obstacle slots in each observation (the nearest sensed ones, at
            most ``max_moving``); 0 (the default) keeps the observation layout of envs
            without moving obstacles (``0 .. max_moving``).
        obs_ages: Whether observations end (before the role) with the age of each neighbour
            slot's latest message, ``M`` entries [steps] clipped to ``[-1, MAX_COMM_DELAY]``
            (``-1``: nothing received yet; 0 for empty slots); False (the default) keeps the
            layout of envs without a channel.
        comm_delay: Control steps every message between robots takes to arrive
            (``0 .. MAX_COMM_DELAY`` = 1000; *Communication* in :mod:`vform_env.env`) [steps].
        comm_loss: Long-run fraction of messages lost, per directed link, in ``[0, 1]``
            (1: nothing ever arrives after the reset) [probability].
        comm_burst: How much longer runs of lost messages last than with independent losses,
            ``>= 1`` (a Gilbert-Elliott channel whose mean run of consecutive losses is
            ``comm_burst / (1 - comm_loss)``; 1: each message lost independently).
        failures: Robot failures, each ``"robot_I@T:MODE"`` (a tuple or list of them, or one
            string with them separated by commas): at time ``T`` [s] robot ``I`` stops
            (``stop``: frozen where it is, an obstacle the others must avoid) or leaves the
            world (``remove``); it terminates and the others re-form the V
            (:func:`vform_model.formation.reform`). Checked against the V at construction.
        reward: Which reward (:mod:`vform_env.rewards`): ``"paper"``, the DMPC's stage cost
            (the weights ``formation`` .. ``collision``; VFormation-v1's), or
            ``"learning"``, bounded terms made for learning (the weights ``tracking`` ..
            ``control``; v2's). What an evaluation scores never depends on it.
        observation: The observation layout (:mod:`vform_env.env`): ``"v1"``, in map units
            with a list of obstacle cells (VFormation-v1's), or ``"v2"``, normalised, with
            the free range in ``obs_sectors`` sectors and ``obs_robots`` nearby robots
            (v2's).
        obs_sectors: v2 observations: body-frame sectors of the free range around the
            robot (``1 .. MAX_SECTORS`` = 360).
        obs_ranges: v2 observations: what a sector holds, ``"gap"`` (the gap to the nearest
            obstacle bearing within it) or ``"ray"`` (how far the disc can travel along its
            centre bearing).
        obs_robots: v2 observations: slots for the nearest robots the range sensor lists
            (``0 .. MAX_NEARBY``).
        random_start: Probability, in ``[0, 1]``, that a reset starts the V at a random
            point of its reference instead of its start (uniform over the reference's
            control steps at which every slot is free; its own generator, seeded by
            ``reset(seed=...)``): training sees every part of a long path in short
            episodes. 0 (the default): every episode starts at the start, nothing drawn.
        length_scale: Multiplies every length and speed default (module docstring, *Length
            scale*), in ``[1e-6, 1e6]``; ``None``: the scenario's (``Scenario.length_scale``,
            1 for the paper's units).
        goal_tolerance: The leader must be this close to the goal to terminate [map units].
        slot_tolerance: Every follower must be this close to its slot to terminate [map units].
        formation: Reward weight of the formation term (squared distance to the target).
        consensus: Reward weight of the consensus term (distance and heading mismatch with
            topology neighbours).
        obstacle: Reward weight of the obstacle term (capped log barrier).
        effort: Reward weight of the control-effort term (``|v|^2``).
        collision: Reward weight of the collision term (new contacts this step).
        tracking: Learning-reward weight of the tracking term (distance to the target).
        heading: Learning-reward weight of the heading term (heading error).
        clearance: Learning-reward weight of the clearance term (an obstacle within
            ``clearance_margin``).
        separation: Learning-reward weight of the separation term (a robot within
            ``clearance_margin``).
        contact: Learning-reward weight of the contact term (a contact began this step).
        control: Learning-reward weight of the control term (the command's size against
            the action box).
        tracking_scale: Where the learning reward's tracking term bends: half its near part
            is spent at ``0.55`` of it [map units].
        clearance_margin: Gap between a robot's disc and an obstacle or another robot's
            disc below which the learning reward's clearance and separation terms grow
            from 0 (1 at contact) [map units].
        obstacle_radius: Distance to an obstacle cell centre where the reward's barrier caps
            (``r_obs``) [map units].
        safety_radius: Distance beyond which the reward's barrier is zero (``r_safe``); at
            most ``obstacle_filter_radius``, since the barrier only sees the cells found within it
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
    sensor_bias_pos: float = 0.0
    sensor_bias_theta_deg: float = 0.0
    measurement_dropout: float = 0.0
    dt: float = 0.1
    physics_substeps: int = 4
    robot_radius: float = 0.3
    v_max: float = 1.0
    w_max: float = math.pi / 4
    obs_obstacles: int = 8
    obs_radius: float = 6.0
    obs_reach: float = 100.0
    max_obstacles: int = 60
    obstacle_filter_radius: float = 6.0
    reference_horizon: int = 5
    sensing_radius: float = 3.0
    max_nearby: int = 8
    max_moving: int = 4
    obs_moving: int = 0
    obs_ages: bool = False
    comm_delay: int = 0
    comm_loss: float = 0.0
    comm_burst: float = 1.0
    failures: tuple[str, ...] = ()
    reward: str = "paper"
    observation: str = "v1"
    obs_sectors: int = 16
    obs_ranges: str = "gap"
    obs_robots: int = 3
    random_start: float = 0.0
    length_scale: float | None = None
    goal_tolerance: float = 0.5
    slot_tolerance: float = 0.5
    formation: float = 1.0
    consensus: float = 0.5
    obstacle: float = 0.1
    effort: float = 0.01
    collision: float = 10.0
    tracking: float = 1.0
    heading: float = 0.5
    clearance: float = 3.0
    separation: float = 1.0
    contact: float = 10.0
    control: float = 0.05
    tracking_scale: float = 1.0
    clearance_margin: float = 1.0
    obstacle_radius: float = 2.5
    safety_radius: float = 4.0

    def __post_init__(self) -> None:
        scale = self.length_scale
        require(
            "length_scale",
            scale is None or (is_real(scale) and 1e-6 <= scale <= 1e6),
            "None or a number in [1e-6, 1e6]",
            scale,
        )
        if scale is not None and scale != 1:
            defaults = {f.name: f.default for f in dataclasses.fields(EnvConfig)}
            for name in (*SCALED_LENGTHS, *SCALED_SPEEDS):
                value = getattr(self, name)
                if is_real(value) and value == defaults[name]:
                    object.__setattr__(self, name, value * scale)
        # leader_index's upper bound is num_robots - 1, checked by FormationSpec.
        optional_int = {
            "num_robots": (2, MAX_ROBOTS),
            "leader_index": (0, math.inf),
            "max_steps": (1, MAX_STEPS),
        }
        for name, (low, high) in optional_int.items():
            value = getattr(self, name)
            bounds = f">= {low}" if high == math.inf else f"in [{low}, {high}]"
            ok = value is None or (is_int(value) and low <= value <= high)
            require(name, ok, f"None or an int {bounds}", value)
        for name in ("spacing", "half_angle_deg"):
            value = getattr(self, name)
            require(name, value is None or (is_real(value) and value > 0), "None or > 0", value)
        require(
            "obs_ages", isinstance(self.obs_ages, bool | np.bool_), "True or False", self.obs_ages
        )
        noise = self.noise
        require(
            "noise",
            noise is None or isinstance(noise, bool | np.bool_),
            "None, True or False",
            noise,
        )
        positive = (
            "sensing_radius",
            "dt",
            "robot_radius",
            "v_max",
            "w_max",
            "obs_radius",
            "obs_reach",
            "obstacle_filter_radius",
            "goal_tolerance",
            "slot_tolerance",
            "obstacle_radius",
            "tracking_scale",
            "clearance_margin",
        )
        for name in positive:
            value = getattr(self, name)
            require(name, is_real(value) and value > 0, "finite and > 0", value)
        # Observations are float32: a bound near its range (3.4e38) would overflow to inf,
        # and no map of MAX_MAP_CELLS cells is a million units across at resolution 1.
        require("obs_reach", self.obs_reach <= 1e6, "<= 1e6 map units", self.obs_reach)
        non_negative = (
            "extra_time",
            "sigma_pos",
            "sigma_theta_deg",
            "sensor_bias_pos",
            "sensor_bias_theta_deg",
            "formation",
            "consensus",
            "obstacle",
            "effort",
            "collision",
            "tracking",
            "heading",
            "clearance",
            "separation",
            "contact",
            "control",
        )
        for name in non_negative:
            value = getattr(self, name)
            require(name, is_real(value) and value >= 0, "finite and >= 0", value)
        for name, choices in (
            ("reward", REWARDS),
            ("observation", OBS_LAYOUTS),
            ("obs_ranges", ("gap", "ray")),
        ):
            value = getattr(self, name)
            require(name, value in choices, " or ".join(repr(c) for c in choices), value)
        require(
            "random_start",
            is_real(self.random_start) and 0 <= self.random_start <= 1,
            "a probability in [0, 1]",
            self.random_start,
        )
        dropout = self.measurement_dropout
        require(
            "measurement_dropout",
            is_real(dropout) and 0 <= dropout < 1,
            "a probability in [0, 1) (1 would never measure after the reset)",
            dropout,
        )
        bounded_int = {
            "physics_substeps": (1, MAX_PHYSICS_SUBSTEPS),
            "reference_horizon": (1, MAX_REFERENCE_HORIZON),
            "obs_obstacles": (0, MAX_OBSTACLE_SLOTS),
            "max_obstacles": (0, MAX_OBSTACLE_SLOTS),
            "max_nearby": (0, MAX_NEARBY),
            "max_moving": (0, MAX_MOVING_SLOTS),
            "obs_moving": (0, MAX_MOVING_SLOTS),
            "comm_delay": (0, MAX_COMM_DELAY),
            "obs_sectors": (1, MAX_SECTORS),
            "obs_robots": (0, MAX_NEARBY),
        }
        for name, (low, high) in bounded_int.items():
            value = getattr(self, name)
            require(
                name, is_int(value) and low <= value <= high, f"an int in [{low}, {high}]", value
            )
        require(
            "obs_moving",
            self.obs_moving <= self.max_moving,
            f"<= max_moving ({self.max_moving}): observations show sensed moving obstacles",
            self.obs_moving,
        )
        require(
            "comm_loss",
            is_real(self.comm_loss) and 0 <= self.comm_loss <= 1,
            "a probability in [0, 1]",
            self.comm_loss,
        )
        require(
            "comm_burst",
            is_real(self.comm_burst) and self.comm_burst >= 1,
            "finite and >= 1 (1: independent losses)",
            self.comm_burst,
        )
        object.__setattr__(self, "failures", failure_strings(self.failures))
        require("dt", MIN_DT <= self.dt <= MAX_DT, f"in [{MIN_DT}, {MAX_DT}] s", self.dt)
        require(
            "extra_time",
            self.extra_time <= MAX_STEPS * self.dt,
            f"<= MAX_STEPS * dt = {MAX_STEPS * self.dt:g} s (episodes are capped at {MAX_STEPS} "
            "steps)",
            self.extra_time,
        )
        require(
            "safety_radius",
            is_real(self.safety_radius) and self.safety_radius > self.obstacle_radius,
            f"> obstacle_radius ({self.obstacle_radius})",
            self.safety_radius,
        )
        # Both are cut at obstacle_filter_radius: observations and the reward's barrier only
        # see the cells env.py finds within it (``nearest_cells_into``), so anything larger
        # would be silently ignored.
        for name in ("obs_radius", "safety_radius"):
            require(
                name,
                getattr(self, name) <= self.obstacle_filter_radius,
                f"<= obstacle_filter_radius ({self.obstacle_filter_radius}): only cells within "
                "it are looked up (raise obstacle_filter_radius too)",
                getattr(self, name),
            )
        angle = self.half_angle_deg
        require("half_angle_deg", angle is None or angle <= 90, "<= 90", angle)
        # Tunnelling: pymunk finds contacts once per substep, so a disc that moves its radius
        # or more in one substep can step past a thin wall (the contact solver may then push
        # it out on the far side) or through another robot (two robots closing head-on
        # approach by twice the step against twice the radius: the same bound). The action
        # box bounds |vx| and |vy| separately, so the speed reaches sqrt(2) v_max. The yaw
        # rate does not enter: a robot is a disc spinning about its centre, so turning moves
        # no point of its boundary; it only turns the body-frame velocity, not its length.
        speed = math.hypot(self.v_max, self.v_max)
        if speed * self.dt / self.physics_substeps >= self.robot_radius:
            needed = math.floor(speed * self.dt / self.robot_radius) + 1
            raise ValueError(
                f"physics_substeps={self.physics_substeps} is too few for v_max={self.v_max}, "
                f"dt={self.dt}, robot_radius={self.robot_radius}: a robot would move "
                f"{speed * self.dt / self.physics_substeps:.3g} >= robot_radius per substep "
                f"(sqrt(2) v_max dt / physics_substeps) and could tunnel through obstacles; "
                f"use physics_substeps >= {needed} or a smaller v_max or dt"
            )

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_overrides(cls, overrides: dict[str, Any]) -> EnvConfig:
        """Builds a config from keyword overrides, rejecting unknown keys."""
        check_keys("env option", cls.field_names(), overrides)
        return cls(**overrides)


def with_max_cycles(overrides: dict[str, Any], max_cycles: Any) -> dict[str, Any]:
    """``overrides`` with PettingZoo's ``max_cycles`` given as ``max_steps``, its alias.

    ``pettingzoo.make`` and ``pettingzoo.test.max_cycles_test`` pass the step cap as
    ``max_cycles``; vform calls it ``max_steps``. Giving both is fine if they agree.

    Raises:
        ValueError: ``max_cycles`` is not ``None`` or an int in ``[1, MAX_STEPS]``, or it
            differs from a ``max_steps`` also given.
    """
    if max_cycles is None:
        return overrides
    require(
        "max_cycles",
        is_int(max_cycles) and 1 <= max_cycles <= MAX_STEPS,
        f"None or an int in [1, {MAX_STEPS}] (the step cap, PettingZoo's name for max_steps)",
        max_cycles,
    )
    steps = overrides.get("max_steps")
    if steps is not None and steps != max_cycles:
        raise ValueError(
            f"max_cycles={max_cycles!r} and max_steps={steps!r} disagree: they are one option "
            "(max_cycles is PettingZoo's name for max_steps); give one of them"
        )
    return {**overrides, "max_steps": max_cycles}
