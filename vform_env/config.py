"""Environment settings: one frozen dataclass, every field documented with its unit.

Unknown keys are errors (:meth:`EnvConfig.from_overrides`), and every value is checked when
the config is built, so a typo or a negative spacing fails at construction, never deep in a
run. ``None`` in a scenario-backed field means "use the scenario's value".

Each field is declared with its doc (unit in brackets), its check and whether it scales
with the length scale, side by side (:func:`vform_model.validation.option`, do-mpc's way);
the class docstring's field list, :data:`SCALED_LENGTHS` and :data:`SCALED_SPEEDS` are read
from those declarations, and only the checks that relate fields to each other are written
out in ``__post_init__``. Upper limits (:mod:`vform_env.limits`) keep a typo from
allocating gigabytes or stalling a step; each field's doc says which applies and why.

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
from dataclasses import dataclass
from typing import Any

import numpy as np

from vform_env.failure_spec import FAILURE_MODES, failure_strings, parse_failure
from vform_env.limits import (
    MAX_COMM_DELAY,
    MAX_DT,
    MAX_MOVING_SLOTS,
    MAX_NEARBY,
    MAX_OBSTACLE_SLOTS,
    MAX_PHYSICS_SUBSTEPS,
    MAX_REFERENCE_HORIZON,
    MAX_ROBOTS,
    MAX_SECTORS,
    MAX_STEPS,
    MIN_DT,
)
from vform_env.observation import OBS_LAYOUTS
from vform_env.rewards import REWARDS
from vform_model.validation import (
    Check,
    check_keys,
    check_options,
    flag,
    int_in,
    is_int,
    is_real,
    non_negative,
    one_of,
    option,
    optional_int,
    options_doc,
    options_of,
    positive,
    probability,
    require,
    scaled_fields,
)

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
    "env_options",
    "failure_strings",
    "parse_failure",
    "scaled_spacing",
    "with_max_cycles",
]

_AT_LEAST_ONE = Check(lambda v: is_real(v) and v >= 1, "finite and >= 1 (1: independent losses)")
_LENGTH_SCALE = Check(
    lambda v: v is None or (is_real(v) and 1e-6 <= v <= 1e6), "None or a number in [1e-6, 1e6]"
)


# The paper's V spacing [map units] (FormationSpec's default), the one length_scale scales.
PAPER_SPACING = 2.0


def scaled_spacing(spacing: float, scale: float | None) -> float:
    """The V's spacing at ``scale``: the paper's spacing times it, any other kept (the
    module docstring's *Length scale*)."""
    if scale is not None and scale != 1.0 and spacing == PAPER_SPACING:
        return spacing * scale
    return spacing


@dataclass(frozen=True)
class EnvConfig:
    """Settings of :class:`vform_env.env.VFormationEnv`.

    Each field's doc (its unit in brackets), check and length scaling are declared with
    it (:func:`vform_model.validation.option`); the list below is generated from them.
    """

    num_robots: int | None = option(
        None,
        (
            "Robots in the V, leader included (``2 .. MAX_ROBOTS`` = 5000); ``None``: the "
            "scenario's."
        ),
        optional_int(2, MAX_ROBOTS),
    )
    spacing: float | None = option(
        None,
        ("Distance between consecutive robots of a branch [map units]; ``None``: the scenario's."),
        positive(optional=True),
    )
    half_angle_deg: float | None = option(
        None,
        "Angle of each branch to the leader's backward axis [deg]; ``None``: the scenario's.",
        positive(optional=True),
    )
    leader_index: int | None = option(
        None,
        ("Index of the physical leader; ``None``: the scenario's (by default the middle robot)."),
        optional_int(0, math.inf),
    )
    max_steps: int | None = option(
        None,
        (
            "Control steps before truncation (``1 .. MAX_STEPS`` = 10^6: a run record keeps every "
            "step); ``None``: the reference's duration plus ``extra_time``."
        ),
        optional_int(1, MAX_STEPS),
    )
    extra_time: float = option(
        30.0,
        (
            "Time allowed after the reference ends when ``max_steps`` is ``None`` (at most "
            "``MAX_STEPS * dt``) [s]."
        ),
        non_negative(),
    )
    noise: bool | None = option(
        None,
        (
            "Whether observations and infos carry Gaussian measurement noise; ``None``: the "
            "scenario's (on in every built-in scenario, as in the paper)."
        ),
        flag(optional=True),
    )
    sigma_pos: float = option(
        0.01,
        (
            "Position noise standard deviation, drawn afresh for every robot and step when "
            "``noise`` is on: any finite value ``>= 0``; paper Table 1 is 0.01, the sensor-fault "
            "conditions go to 100x that (1.0) [map units]."
        ),
        non_negative(),
        scales="length",
    )
    sigma_theta_deg: float = option(
        0.1,
        (
            "Heading noise standard deviation, likewise: any finite value ``>= 0``; Table 1 is "
            "0.1, 100x is 10 [deg]."
        ),
        non_negative(),
    )
    sensor_bias_pos: float = option(
        0.0,
        (
            "Standard deviation of a per-robot *constant* position bias (a sensor fault): at "
            "every reset each robot draws ``[bx, by]`` from ``N(0, sensor_bias_pos^2)`` (world "
            "frame), added to every position it measures that episode. Any finite value ``>= 0``; "
            "0 (the default): no bias and nothing drawn. Applies whether or not ``noise`` is on "
            "[map units]."
        ),
        non_negative(),
        scales="length",
    )
    sensor_bias_theta_deg: float = option(
        0.0,
        (
            "Standard deviation of the per-robot constant heading bias, drawn with the position "
            "bias and likewise added to every heading measured that episode; any finite value "
            "``>= 0`` (0: none) [deg]."
        ),
        non_negative(),
    )
    measurement_dropout: float = option(
        0.0,
        (
            "Probability, in ``[0, 1)``, that a robot's own pose measurement is missing at a "
            "step, independently per robot and step (the first measurement of an episode, at "
            "reset, is never missing). A robot whose measurement is missing keeps its last "
            "measured pose; everything built from measured poses (its observation, ``infos`` "
            "``pose``, obstacle cells, and what the others get of it as a neighbour or nearby "
            'robot) uses that held pose, and ``infos[agent]["measurement_age"]`` counts the steps '
            "since its last fresh measurement. 0 (the default): never missing, and nothing drawn."
        ),
        probability(below_one=True, why=" (1 would never measure after the reset)"),
    )
    dt: float = option(
        0.1,
        (
            "Control period ``Ts``, in ``[MIN_DT, MAX_DT]`` = [1 ms, 10 s] (the reference is "
            "tabulated at every multiple of dt) [s]."
        ),
        positive(),
    )
    physics_substeps: int = option(
        4,
        (
            "pymunk steps per control period (``1 .. MAX_PHYSICS_SUBSTEPS`` = 1000). Enough of "
            "them that no robot moves its radius in one substep: ``sqrt(2) v_max dt / "
            "physics_substeps < robot_radius``, or robots could tunnel through thin obstacles and "
            "each other."
        ),
        int_in(1, MAX_PHYSICS_SUBSTEPS),
    )
    robot_radius: float = option(
        0.3,
        "Radius of each robot's disc [map units].",
        positive(),
        scales="length",
    )
    v_max: float = option(
        1.0,
        (
            "Bound on ``|vx|`` and ``|vy|``, the action box, so speeds reach ``sqrt(2) v_max`` "
            "[map units / s]."
        ),
        positive(),
        scales="speed",
    )
    w_max: float = option(
        math.pi / 4,
        "Bound on ``|w|``, the action box [rad / s].",
        positive(),
    )
    obs_obstacles: int = option(
        8,
        (
            "Nearest obstacle cells in each observation (padded and masked; ``0 .. "
            "MAX_OBSTACLE_SLOTS`` = 10^4)."
        ),
        int_in(0, MAX_OBSTACLE_SLOTS),
    )
    obs_radius: float = option(
        6.0,
        (
            "Obstacle cells farther than this are left out of observations; at most "
            "``obstacle_filter_radius``, the radius cells are looked up in [map units]."
        ),
        positive(),
        scales="length",
    )
    obs_reach: float = option(
        100.0,
        (
            "Bound of the observations' position entries (the error to the target and the "
            "neighbours' relative positions, each component): larger values are clipped to it. "
            "Robots are not walled in, so positions have no physical bound; this one is "
            "independent of the map so that envs on different maps share one observation space (a "
            "suite's sub-envs must) and a normalised observation means the same on every map. The "
            "default covers the built-in maps (at most 106 x 70) short of a formation torn across "
            "their corners [map units]."
        ),
        positive(),
        scales="length",
    )
    max_obstacles: int = option(
        60,
        (
            'Nearest obstacle cells in ``infos[agent]["obstacles"]`` (the controller\'s '
            "``K_near``; ``0 .. MAX_OBSTACLE_SLOTS``)."
        ),
        int_in(0, MAX_OBSTACLE_SLOTS),
    )
    obstacle_filter_radius: float = option(
        6.0,
        (
            'Search radius for ``infos[agent]["obstacles"]`` (``r_filter``; the controller\'s '
            "field of the same name) [map units]."
        ),
        positive(),
        scales="length",
    )
    reference_horizon: int = option(
        5,
        (
            'Steps of the leader\'s reference in ``infos[agent]["reference"]`` (``1 .. '
            "MAX_REFERENCE_HORIZON`` = 1000)."
        ),
        int_in(1, MAX_REFERENCE_HORIZON),
    )
    sensing_radius: float = option(
        3.0,
        (
            "Other robots within this distance of a robot's measured position are listed in "
            '``infos[agent]["nearby_index"]`` (what an onboard range sensor would see, '
            "independent of the communication topology) [map units]."
        ),
        positive(),
        scales="length",
    )
    max_nearby: int = option(
        8,
        (
            "Most robots the range sensor reports: the nearest ``max_nearby`` of those within "
            "``sensing_radius`` (``0 .. MAX_NEARBY`` = 4999). The infos' ``nearby_*`` entries "
            "have ``K = min(max_nearby, N - 1)`` slots, padded and masked (a fixed shape any "
            "client can stack); the default 8 reports everyone in range for up to 9 robots."
        ),
        int_in(0, MAX_NEARBY),
    )
    max_moving: int = option(
        4,
        (
            'Moving obstacles in ``infos[agent]["moving_*"]``: the nearest ``max_moving`` of '
            "those whose disc comes within ``sensing_radius`` of the robot's measured position, "
            "padded and masked (``0 .. MAX_MOVING_SLOTS`` = 1000)."
        ),
        int_in(0, MAX_MOVING_SLOTS),
    )
    obs_moving: int = option(
        0,
        (
            "Moving-obstacle slots in each observation (the nearest sensed ones, at most "
            "``max_moving``); 0 (the default) keeps the observation layout of envs without moving "
            "obstacles (``0 .. max_moving``)."
        ),
        int_in(0, MAX_MOVING_SLOTS),
    )
    obs_ages: bool = option(
        False,
        (
            "Whether observations end (before the role) with the age of each neighbour slot's "
            "latest message, ``M`` entries [steps] clipped to ``[-1, MAX_COMM_DELAY]`` (``-1``: "
            "nothing received yet; 0 for empty slots); False (the default) keeps the layout of "
            "envs without a channel."
        ),
        flag(),
    )
    comm_delay: int = option(
        0,
        (
            "Control steps every message between robots takes to arrive (``0 .. MAX_COMM_DELAY`` "
            "= 1000; *Communication* in :mod:`vform_env.env`) [steps]."
        ),
        int_in(0, MAX_COMM_DELAY),
    )
    comm_loss: float = option(
        0.0,
        (
            "Long-run fraction of messages lost, per directed link, in ``[0, 1]`` (1: nothing "
            "ever arrives after the reset) [probability]."
        ),
        probability(),
    )
    comm_burst: float = option(
        1.0,
        (
            "How much longer runs of lost messages last than with independent losses, ``>= 1`` (a "
            "Gilbert-Elliott channel whose mean run of consecutive losses is ``comm_burst / (1 - "
            "comm_loss)``; 1: each message lost independently)."
        ),
        _AT_LEAST_ONE,
    )
    failures: tuple[str, ...] = option(
        (),
        (
            'Robot failures, each ``"robot_I@T:MODE"`` (a tuple or list of them, or one string '
            "with them separated by commas): at time ``T`` [s] robot ``I`` stops (``stop``: "
            "frozen where it is, an obstacle the others must avoid) or leaves the world "
            "(``remove``); it terminates and the others re-form the V "
            "(:func:`vform_model.formation.reform`). Checked against the V at construction."
        ),
    )
    reward: str = option(
        "paper",
        (
            'Which reward (:mod:`vform_env.rewards`): ``"paper"``, the DMPC\'s stage cost (the '
            'weights ``formation`` .. ``collision``; VFormation-v1\'s), or ``"learning"``, bounded '
            "terms made for learning (the weights ``tracking`` .. ``control``; v2's). What an "
            "evaluation scores never depends on it."
        ),
        one_of(REWARDS),
    )
    observation: str = option(
        "v1",
        (
            'The observation layout (:mod:`vform_env.env`): ``"v1"``, in map units with a list of '
            'obstacle cells (VFormation-v1\'s), or ``"v2"``, normalised, with the free range in '
            "``obs_sectors`` sectors and ``obs_robots`` nearby robots (v2's)."
        ),
        one_of(OBS_LAYOUTS),
    )
    obs_sectors: int = option(
        16,
        (
            "v2 observations: body-frame sectors of the free range around the robot (``1 .. "
            "MAX_SECTORS`` = 360)."
        ),
        int_in(1, MAX_SECTORS),
    )
    obs_ranges: str = option(
        "gap",
        (
            'v2 observations: what a sector holds, ``"gap"`` (the gap to the nearest obstacle '
            'bearing within it) or ``"ray"`` (how far the disc can travel along its centre '
            "bearing)."
        ),
        one_of(("gap", "ray")),
    )
    obs_robots: int = option(
        3,
        (
            "v2 observations: slots for the nearest robots the range sensor lists (``0 .. "
            "MAX_NEARBY``)."
        ),
        int_in(0, MAX_NEARBY),
    )
    random_start: float = option(
        0.0,
        (
            "Probability, in ``[0, 1]``, that a reset starts the V at a random point of its "
            "reference instead of its start (uniform over the reference's control steps at which "
            "every slot is free; its own generator, seeded by ``reset(seed=...)``): training sees "
            "every part of a long path in short episodes. 0 (the default): every episode starts "
            "at the start, nothing drawn."
        ),
        probability(),
    )
    length_scale: float | None = option(
        None,
        (
            "Multiplies every length and speed default (module docstring, *Length scale*), in "
            "``[1e-6, 1e6]``; ``None``: the scenario's (``Scenario.length_scale``, 1 for the "
            "paper's units)."
        ),
        _LENGTH_SCALE,
    )
    goal_tolerance: float = option(
        0.5,
        "The leader must be this close to the goal to terminate [map units].",
        positive(),
        scales="length",
    )
    slot_tolerance: float = option(
        0.5,
        "Every follower must be this close to its slot to terminate [map units].",
        positive(),
        scales="length",
    )
    formation: float = option(
        1.0,
        "Reward weight of the formation term (squared distance to the target).",
        non_negative(),
    )
    consensus: float = option(
        0.5,
        (
            "Reward weight of the consensus term (distance and heading mismatch with topology "
            "neighbours)."
        ),
        non_negative(),
    )
    obstacle: float = option(
        0.1,
        "Reward weight of the obstacle term (capped log barrier).",
        non_negative(),
    )
    effort: float = option(
        0.01,
        "Reward weight of the control-effort term (``|v|^2``).",
        non_negative(),
    )
    collision: float = option(
        10.0,
        "Reward weight of the collision term (new contacts this step).",
        non_negative(),
    )
    tracking: float = option(
        1.0,
        "Learning-reward weight of the tracking term (distance to the target).",
        non_negative(),
    )
    heading: float = option(
        0.5,
        "Learning-reward weight of the heading term (heading error).",
        non_negative(),
    )
    clearance: float = option(
        3.0,
        ("Learning-reward weight of the clearance term (an obstacle within ``clearance_margin``)."),
        non_negative(),
    )
    separation: float = option(
        1.0,
        "Learning-reward weight of the separation term (a robot within ``clearance_margin``).",
        non_negative(),
    )
    contact: float = option(
        10.0,
        "Learning-reward weight of the contact term (a contact began this step).",
        non_negative(),
    )
    control: float = option(
        0.05,
        ("Learning-reward weight of the control term (the command's size against the action box)."),
        non_negative(),
    )
    tracking_scale: float = option(
        1.0,
        (
            "Where the learning reward's tracking term bends: half its near part is spent at "
            "``0.55`` of it [map units]."
        ),
        positive(),
        scales="length",
    )
    clearance_margin: float = option(
        1.0,
        (
            "Gap between a robot's disc and an obstacle or another robot's disc below which the "
            "learning reward's clearance and separation terms grow from 0 (1 at contact) [map "
            "units]."
        ),
        positive(),
        scales="length",
    )
    obstacle_radius: float = option(
        2.5,
        (
            "Distance to an obstacle cell centre where the reward's barrier caps (``r_obs``) [map "
            "units]."
        ),
        positive(),
        scales="length",
    )
    safety_radius: float = option(
        4.0,
        (
            "Distance beyond which the reward's barrier is zero (``r_safe``); at most "
            "``obstacle_filter_radius``, since the barrier only sees the cells found within it "
            "[map units]."
        ),
        scales="length",
    )

    def __post_init__(self) -> None:
        scale = self.length_scale
        _LENGTH_SCALE("length_scale", scale)
        if scale is not None and scale != 1:
            for f in options_of(EnvConfig):
                value = getattr(self, f.name)
                if f.metadata["scales"] and is_real(value) and value == f.default:
                    object.__setattr__(self, f.name, value * scale)
        check_options(self)  # each field's own check, declared beside it
        # What relates fields to each other (leader_index's upper bound, num_robots - 1, is
        # FormationSpec's).
        # Observations are float32: a bound near its range (3.4e38) would overflow to inf,
        # and no map of MAX_MAP_CELLS cells is a million units across at resolution 1.
        require("obs_reach", self.obs_reach <= 1e6, "<= 1e6 map units", self.obs_reach)
        require(
            "obs_moving",
            self.obs_moving <= self.max_moving,
            f"<= max_moving ({self.max_moving}): observations show sensed moving obstacles",
            self.obs_moving,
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
    def field_doc(cls, name: str) -> str:
        """The doc of field ``name`` (its unit in brackets)."""
        return next(f.metadata["doc"] for f in options_of(cls) if f.name == name)

    @classmethod
    def from_overrides(cls, overrides: dict[str, Any]) -> EnvConfig:
        """Builds a config from keyword overrides, rejecting unknown keys."""
        check_keys("env option", cls.field_names(), overrides)
        return cls(**overrides)


EnvConfig.__doc__ = (EnvConfig.__doc__ or "").rstrip() + "\n\n" + options_doc(EnvConfig)


def env_options(env: Any, changed_only: bool = False) -> dict[str, Any] | None:
    """Every option ``env`` (a vform env, wrapped or not) runs under, as JSON holds it: its
    ``options``, none left to the scenario, ``failures`` as one comma string (as ``--set``
    takes it; a JSON list would read as "varied over a suite"). ``changed_only``: only those
    that differ from :class:`EnvConfig`'s defaults (a run's ``meta.json``). ``None`` for an
    env that is not a vform env. The one reading of the options in force: runs, training
    summaries and model provenance all record this."""
    options = getattr(getattr(env, "unwrapped", env), "options", None)
    if not isinstance(options, EnvConfig):
        return None
    default = EnvConfig()
    out = {}
    for name in EnvConfig.field_names():
        value = getattr(options, name)
        if changed_only and value == getattr(default, name):
            continue
        if name == "failures":
            value = ",".join(value)
        out[name] = value.item() if isinstance(value, np.generic) else value
    return out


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


SCALED_LENGTHS = scaled_fields(EnvConfig, "length")
"""The length fields ``length_scale`` multiplies when left at their defaults (module
docstring, *Length scale*): read from the fields' declarations."""
SCALED_SPEEDS = scaled_fields(EnvConfig, "speed")
"""The speed fields it multiplies likewise."""
