"""V-formation of omnidirectional robots among grid obstacles — a PettingZoo parallel env.

:Import: ``from vform_env import vform_v2; env = vform_v2.parallel_env()``
:Registered as: ``pettingzoo.make("parallel" or "aec", "vform/VFormation-v2", ...)``
:Actions: Continuous
:Parallel API: Yes (``vform_v2.env()`` is the AEC form, ``raw_env()`` unwrapped)
:Agents: ``robot_0 ... robot_{N-1}`` (N = 5 by default, leader ``robot_2``)
:Action shape: ``(3,)``
:Action values: ``Box([-v_max, -v_max, -w_max], [v_max, v_max, w_max])``
:Observation shape: v2: ``(9 + 4 M + S + 3 R + 6 P + A + 3,)`` = ``(45,)`` by default
    (M = 2, S = ``obs_sectors`` = 16, R = ``obs_robots`` = 3, P = ``obs_moving`` = 0,
    A = M if ``obs_ages`` else 0); v1: ``(9 + 4 M + 3 K + 6 P + A + 3,)`` = ``(44,)``
    (K = ``obs_obstacles`` = 8)
:Observation values: finite, entry by entry (tables below), float32; v2's normalised
:State shape: ``(6 N,)``: true poses then targets, finite bounds, float32

Description
-----------
``VFormation-v2`` (``vform_v2``, the unversioned ``vform_env.parallel_env``) is the env with
``reward="learning"`` and ``observation="v2"``; ``VFormation-v1`` (``vform_v1``) keeps the
paper's stage cost and the v1 layout, as they were. Both have the same dynamics, scenarios,
infos (but for the reward's terms) and termination: a policy reading infos, the DMPC's,
flies both alike, bit for bit.

A V of omnidirectional robots tracks a reference path on an occupancy-grid map (the paper's
hierarchical virtual-leader task). The physical leader tracks the reference; every follower
tracks its *virtual leader* (its parent in the layered topology of
:mod:`vform_model.formation`) at a fixed offset in the parent's body frame. Robots are discs
simulated with pymunk (:mod:`vform_env.world`): they really collide with obstacle cells and
with each other, and every collision is counted.

Action space
------------
A body-frame velocity command ``[vx, vy, w]``: a numpy array of floats or ints, or a list /
tuple of three real numbers. Finite values outside the box, however large (``1e308``), are
clipped to it and counted in ``infos``. Anything else raises ``ValueError`` naming the agent
and what is wrong, before anything moves: NaN / inf, a value too large for a float64
(``10**400``), strings, bytes, booleans, complex numbers, ``None``, object arrays, masked
arrays (whose mask would be silently dropped), a wrong or ragged shape, an unknown or a
missing agent.

Observation space
-----------------
Every agent gets the same fixed-size float32 vector, built from *measured* poses (true pose
plus Gaussian noise when ``noise`` is on, and the sensor faults below when set). Body frame =
the robot's measured pose. The layout is the ``observation`` option's.

**v2** (``observation="v2"``, VFormation-v2's): every entry normalised, so that one policy
reads the same numbers on maps at any length scale. Lengths of the V are in its spacing
(clipped to ``+-OBS_SPAN`` = 10 spacings), sensor ranges in their radius, speeds in the
action box:

==========================  ==========================================  ====================
entries                     meaning                                     bound
==========================  ==========================================  ====================
``[0:3]``                   own last applied command / ``[v_max,        ``[-1, 1]``
                            v_max, w_max]``
``[3:5]``                   target minus own position, body frame, in   ``+-10``
                            V spacings
``[5]``                     wrapped heading error / pi                  ``[-1, 1]``
``[6:8]``                   the target's motion (as in v1), body        ``+-sqrt(2)``
                            frame, / v_max
``[8]``                     the target's turn rate / w_max              ``[-1, 1]``
``[9 : 9+4M]``              M neighbour slots: ``[dx, dy]`` in V        ``+-10``, ``[-1,
                            spacings, ``dtheta / pi``, ``mask``         1]``, ``[0, 1]``
``[.. : .. + S]``           the free range in S = ``obs_sectors``       ``[0, 1]``
                            body-frame sectors (sector ``q`` bears
                            ``-pi + (q + 1/2) 2 pi / S``): the gap
                            from the robot's disc to the nearest
                            obstacle cell's square or sensed moving
                            disc whose centre bears in it, /
                            ``obs_radius``; 1: nothing within
                            ``obs_radius`` (from the ``max_obstacles``
                            cells the infos list, the nearest within
                            ``obstacle_filter_radius``)
``[.. : .. + 3R]``          the R = ``obs_robots`` nearest robots of    ``[-1, 1]``, ``[0,
                            the range sensor (``nearby_*``): ``[dx,     1]``
                            dy]`` body frame / ``sensing_radius``,
                            ``mask``
``[.. : .. + 6P]``          P = ``obs_moving`` sensed moving obstacles  ``+-4``, radius
                            (none by default): ``[dx, dy]`` and radius  ``[0, 4]``, ``[0,
                            / ``sensing_radius``, ``[vx, vy]`` /        1]``
                            v_max, ``mask``
``[.. : .. + M]``           with ``obs_ages``: each neighbour slot's    ``[-0.01, 1]``
                            message age, in hundreds of steps
last 3                      role, as in v1                              as in v1
==========================  ==========================================  ====================

**v1** (``observation="v1"``, VFormation-v1's), in map units:

==========================  ==========================================  =====================
entries                     meaning                                     bound
==========================  ==========================================  =====================
``[0:3]``                   own last applied command ``[vx, vy, w]``    the action box
                            (body frame) [map units/s, rad/s]
``[3:5]``                   target position minus own position, body    ``+-obs_reach``
                            frame [map units]
``[5]``                     wrapped heading error ``theta_target -      ``[-pi, pi]``
                            theta`` [rad]
``[6:8]``                   the target's motion, body frame: the        ``+-sqrt(2) v_max``
                            leader's reference velocity, a follower's
                            parent's last command [map units/s]
``[8]``                     the target's turn rate [rad/s]              ``+-w_max``
``[9 : 9+4M]``              M neighbour slots (parent, then children):
                            ``[dx, dy]`` relative position, body frame  ``+-obs_reach``
                            ``dtheta`` wrapped relative heading         ``[-pi, pi]``
                            ``mask`` (zeros and mask 0 when empty)      ``[0, 1]``
``[9+4M : 9+4M+3K]``        the K nearest obstacle-cell centres within
                            ``obs_radius``, nearest first:
                            ``[dx, dy]`` body frame                     ``+-obs_radius``
                            ``mask`` (zeros and mask 0 as padding)      ``[0, 1]``
``[.. : .. + 6P]``          the P = ``obs_moving`` nearest sensed
                            moving obstacles (none by default):
                            ``[dx, dy]`` centre, body frame             ``+-obs_reach``
                            ``[vx, vy]`` velocity, body frame           ``+-obs_reach``
                            ``radius``                                  ``[0, obs_reach]``
                            ``mask`` (zeros and mask 0 as padding)      ``[0, 1]``
``[.. : .. + M]``           with ``obs_ages``: each neighbour slot's    ``[-1, 1000]``
                            message age [steps] (*Communication*)
last 3                      role: ``is_leader``, ``branch`` (+1 left,   ``[0, 1]``, ``[-1, 1]``,
                            -1 right, 0 leader), ``layer / max_layer``  ``[0, 1]``
==========================  ==========================================  =====================

Commands, headings, obstacle cells, masks and roles are bounded by construction; the
target's motion by the action box (a parent's command) or by the reference, which is timed
to at most ``v_max`` and ``w_max``. Positions are not bounded (the map has no walls; outside
it is free space): ``obs_reach`` (an option, 100 map units by default) caps them, the same
on every map, so that envs on different maps share one observation space. A value beyond
its bound (a robot far from its target, a noise draw of many sigmas) is clipped to it:
every observation is inside ``observation_space``.

A robot's *target* is what its errors are measured against: the reference pose at the
current time for the leader; for a follower, its parent's pose composed with the follower's
offset in the parent's frame, with the parent's heading. In the observation, the parent's
pose and command (``[3:9]``) and the neighbours' poses are what the robot last *received*
(*Communication* below); the reward and the metrics use the true targets.

Rewards
-------
``reward_i = -sum_k weight_k * term_k[i]``: the terms of the ``reward`` option's reward
(:mod:`vform_env.rewards`, every one evaluated on the true state), each weighted by the
config field of its name and listed per agent in ``infos[agent]["reward_<term>"]``. What
``vform compare`` scores never reads a reward.

* ``reward="learning"`` (VFormation-v2's), every term in ``[0, 1]``, so a step's reward is
  in ``[-(sum of the weights), 0]`` (``-15.55`` at the defaults, about ``-0.1`` when
  tracking well): ``tracking`` (the distance to the target, ``0.7 tanh(e / s) + 0.3 tanh(e
  / 10 s)``, ``s`` = ``tracking_scale``), ``heading`` (``|heading error| / pi``),
  ``clearance`` and ``separation`` (``(1 - gap / clearance_margin)^2`` where an obstacle's
  square or a moving disc, or another robot's disc, comes within ``clearance_margin`` of
  the robot's disc), ``contact`` (1 on a step a contact began), ``control`` (the command's
  size in the action box).
* ``reward="paper"`` (VFormation-v1's): ``-(formation * f_i + consensus * c_i + obstacle *
  o_i + effort * e_i + collision * k_i)`` (:func:`vform_env.rewards.stage_terms`): squared
  target error, consensus mismatch with topology neighbours, capped log barrier to nearby
  obstacle cells, ``|v|^2``, new collisions.

Starting state
--------------
Every robot in its slot of the V laid out on the reference's pose, at rest: at the
reference's start, at ``reset(options={"start_time": t})``'s time ``t`` (rounded to a
control step; every slot must be in the map and clear of obstacles there), or, with
probability ``random_start`` (an option, 0 by default; ``vform train`` sets 0.8), at a
random control step of the reference where every slot is (``env.free_start_rows``), drawn
from a stream of its own seeded by ``reset(seed=...)``. Env time is then the reference's
time at the start, ``steps`` counts from 0, and ``max_steps`` caps the steps of the
episode.

Episode end
-----------
Every agent terminates when the formation reaches the goal: the reference has ended, the
leader is within ``goal_tolerance`` of the goal and every follower within ``slot_tolerance``
of its target, all on the true state (:func:`vform_model.rules.formation_at_goal`, the rule
the metrics score runs by too). Every agent is truncated after ``max_steps`` control steps
(``max_cycles``, PettingZoo's name for it, is accepted too).

Arguments
---------
``vform_v2.parallel_env(scenario="paper", render_mode=None, max_cycles=None, **overrides)``
(and ``env``, ``raw_env`` and ``vform_v1``'s three, which take the same arguments, as does
``pettingzoo.make``):
``scenario`` is a registry name (:func:`vform_env.scenarios.names`) or a
:class:`vform_env.scenario.Scenario`; ``render_mode`` is ``None``, ``"rgb_array"`` or
``"human"`` (a pygame window); ``max_cycles`` is PettingZoo's name for ``max_steps`` (what
``pettingzoo.make`` and ``pettingzoo.test.max_cycles_test`` pass; giving both with
different values is an error); ``overrides`` are :class:`vform_env.config.EnvConfig`
fields (``num_robots``, ``max_steps``, ``noise``, reward weights, ...). Unknown or invalid
overrides raise ``ValueError`` at construction.

The true state is available for metrics through :attr:`VFormationEnv.true_poses`,
:attr:`VFormationEnv.targets` and :meth:`VFormationEnv.state`.

Measurements and sensor faults
------------------------------
Each robot measures its own pose once per step (and at the reset): true pose plus Gaussian
noise (``noise``, ``sigma_pos``, ``sigma_theta_deg``), plus a per-robot constant bias drawn
at the reset (``sensor_bias_pos``, ``sensor_bias_theta_deg``); with probability
``measurement_dropout`` a measurement is missing and the last one is kept
(``infos[agent]["measurement_age"]`` counts the steps). That ``(N, 3)`` array
(``env.measured_poses``) is all any policy learns of where the robots are.
:mod:`vform_env.sensors` documents the model and the order of the seeded draws.

Moving obstacles
----------------
A scenario may hold discs moving along waypoint paths (``Scenario.moving_obstacles``,
:mod:`vform_env.moving`): pymunk kinematic bodies that push robots (a new contact counts as
a collision) and are not pushed. A robot senses those whose disc comes within
``sensing_radius``, nearest disc first: ``max_moving`` slots in ``infos``, ``obs_moving``
in its observation. ``env.moving_obstacle_positions`` / ``moving_obstacle_radius`` give the
truth (for metrics).

Communication
-------------
Everything a robot learns *from another robot* passes through a channel that can delay
(``comm_delay``) and lose (``comm_loss``, ``comm_burst``) messages
(:mod:`vform_env.channel`): its ``neighbour_poses``, the parent and neighbour entries of its
observation (its target is built from its parent's pose as last received) are the latest
messages it holds, ``infos[agent]["neighbour_age"]`` their age (``obs_ages``: also in the
observation). The range sensor's ``nearby_*`` robots are not communication. By default
every message arrives at once, as before the channel existed. Controllers that send more
than a pose (the DMPC sends its predicted horizon) read their own messages by these ages:
the same links, the same losses.

Robot failures
--------------
``failures=("robot_1@40.0:stop", "robot_2@90.0:remove")``: a robot stops dead (an obstacle
the others must avoid) or leaves the world at its time, terminates alone, and the others
re-form the V of ``N - 1`` (their infos describe the new V from that step on; shapes do not
change). ``env.failed_at`` says when. :mod:`vform_env.failures` documents the rule.

State
-----
``state()`` is ``(6 N,)`` float32: every robot's true pose ``[x, y, theta]``, then every
robot's target (from the true state), positions clipped to the *arena* and headings wrapped
to ``[-pi, pi)`` (the simulator's headings are unwrapped: they grow without bound as a robot
turns). The arena (``env.arena``, ``(xmin, xmax, ymin, ymax)``) is the map's extent grown on
every side by the formation's span (the largest slot distance from the leader) plus its
spacing: where a formation flying its map can be. ``state_space`` is the Box of those
bounds.

Infos
-----
``infos[agent]`` carries structured data so that no controller slices observations. Every
agent's infos have the same keys, shapes and dtypes, fixed for the env's lifetime, so any
client can stack them over agents, envs or steps; other robots are named by their index
(``env.possible_agents[j]``), lists are padded and masked. A client may keep and stack
what it got, and nothing it does to it reaches the env or another step's infos. The arrays
of what changes from step to step are new at each step and writable. Those of what does
not are built once, shared by every step and agent, and read-only (writing raises
``ValueError``; ``.copy()`` one to modify it): the lineup's ``offset``, ``formation_offset``,
``neighbour_index`` and ``neighbour_mask`` (a failure builds new ones), and ``reference`` /
``reference_velocity`` (views of the env's tables). Scalars are numpy scalars, immutable.
``env.info_layout`` gives ``{key: (shape, dtype)}``. M = ``env.max_neighbours``,
K = ``env.max_nearby`` = ``min(max_nearby, N - 1)``, O = ``max_obstacles``,
H = ``reference_horizon``:

======================  ===========  =======  ==============================================
key                     shape        dtype    meaning
======================  ===========  =======  ==============================================
``agent_index``         ``()``       int64    this agent's index ``i``
``pose``                ``(3,)``     float64  measured pose ``[x, y, theta]`` (theta
                                              unwrapped)
``measurement_age``     ``()``       int64    steps since this robot's last fresh pose
                                              measurement (0 when fresh; ``pose`` is held
                                              while it grows: *Measurements* above)
``parent``              ``()``       int64    the virtual leader's index, ``-1`` for the
                                              leader
``layer``               ``()``       int64    layer in the topology, 0 for the leader
``offset``              ``(2,)``     float64  target offset in the parent's frame (leader:
                                              0)
``formation_offset``    ``(2,)``     float64  slot in the leader's frame
``neighbour_index``     ``(M,)``     int64    topology neighbours, parent first, ``-1``
                                              padding
``neighbour_mask``      ``(M,)``     bool     ``True`` where ``neighbour_index`` holds one
``neighbour_poses``     ``(M, 3)``   float64  their poses as last received
                                              (*Communication*), zeros as padding
``neighbour_age``       ``(M,)``     int64    steps since each was sent; ``-1`` nothing yet,
                                              0 as padding
``nearby_index``        ``(K,)``     int64    the K nearest other robots within
                                              ``sensing_radius`` of the measured position,
                                              nearest first (ties by index), ``-1`` padding
``nearby_mask``         ``(K,)``     bool     ``True`` where ``nearby_index`` holds one
``nearby_poses``        ``(K, 3)``   float64  their measured poses, zeros as padding
``obstacles``           ``(O, 2)``   float64  world centres of the nearest occupied cells
                                              within ``obstacle_filter_radius`` of the
                                              measured position, nearest first, zeros
                                              padding
``obstacle_mask``       ``(O,)``     bool     ``True`` where ``obstacles`` holds a cell
``moving_position``     ``(P, 2)``   float64  centres of the sensed moving obstacles,
                                              nearest disc first, zeros as padding (P =
                                              ``max_moving``)
``moving_velocity``     ``(P, 2)``   float64  their velocities [map units / s]
``moving_radius``       ``(P,)``     float64  their radii
``moving_mask``         ``(P,)``     bool     ``True`` where a slot holds one
``reference``           ``(H+1,3)``  float64  the leader's reference poses at ``t, t + dt,
                                              ..., t + H dt``
``reference_velocity``  ``(H+1,3)``  float64  its body-frame ``[v, 0, w]``
``time``                ``()``       float64  env time [s]
``reward_<term>``       ``()``       float64  one per reward term (``reward_formation``,
                                              ``reward_consensus``, ``reward_obstacle``,
                                              ``reward_effort``, ``reward_collision``)
``collisions``          ``()``       int64    contacts begun this step
``collisions_total``    ``()``       int64    contacts so far this episode
``action_clipped``      ``()``       int64    1 if this step's action was clipped, else 0
``clipped_actions``     ``()``       int64    actions clipped so far this episode
======================  ===========  =======  ==============================================

Copying and pickling
--------------------
``copy.deepcopy(env)`` *branches* the episode: the copy has the same poses, velocities,
contacts and collision counts, noise RNG state, sensor biases and measurement ages, step
count and last observation, and for the same actions its next steps return bit-identical
observations, rewards and infos. The two share nothing mutable (the map, scenario,
reference and config are immutable and shared); stepping either leaves the other as it
was. A copy rebuilds the physics and replays at most about a thousand control steps of it
(:mod:`vform_env.world` says why and when more): a few to about 20 milliseconds. A render
window is not copied: the copy opens its own when it first renders.

``pickle`` (and ``copy.copy``) follow PettingZoo's ``EzPickle`` convention instead: they
rebuild the env from its constructor arguments only, so the result has the same
configuration but is un-reset; call ``reset()`` on it (the same seed replays the same
episode). This is what vectorised envs that ship envs to worker processes rely on.

Version history
---------------
* v2: the ``learning`` reward and the normalised ``v2`` observations by default, random
  starts; ``reset`` checks its seed and options. v1 is kept beside it.
* v1: infos any client can stack, finite observation bounds, ``state_space``, registered
  as ``vform/VFormation-v1``; later, with defaults that change nothing: sensor faults,
  moving obstacles, the channel, robot failures.
* v0: the first version.

What changed in each, and what stayed bit for bit the same: ``docs/changelog.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from vform_env.actions import action_matrix, check_reset_arguments
from vform_env.agents import AgentTopology, Lineup, check_start_poses
from vform_env.channel import Channel
from vform_env.config import EnvConfig, scaled_spacing, with_max_cycles
from vform_env.failures import FailureSchedule
from vform_env.gridcache import NearbyCells
from vform_env.infos import InfoBuilder
from vform_env.limits import MAX_STEPS
from vform_env.moving import MovingSet
from vform_env.perception import Perception
from vform_env.render import Renderer
from vform_env.rewards import REWARD_TERMS
from vform_env.scenario import Scenario
from vform_env.scenarios import get_scenario
from vform_env.sensors import Sensors
from vform_env.spaces import build_spaces
from vform_env.world import World
from vform_model.formation import Formation, FormationSpec
from vform_model.geometry import wrap_to_pi

__all__ = ["VFormationEnv"]


def _formation(config: EnvConfig, base: FormationSpec, scale: float | None) -> FormationSpec:
    """The V flown: the env options' fields where given, else ``base``'s, the paper's spacing
    scaled by the length scale (config's *Length scale*)."""
    spacing = scaled_spacing(base.spacing, scale)
    return FormationSpec(
        num_robots=base.num_robots if config.num_robots is None else config.num_robots,
        spacing=spacing if config.spacing is None else config.spacing,
        half_angle_deg=base.half_angle_deg
        if config.half_angle_deg is None
        else config.half_angle_deg,
        leader_index=base.leader_index if config.leader_index is None else config.leader_index,
    )


# The channel's generator is seeded with [seed, this]: a stream of its own; the random
# start's with [seed, _START_STREAM].
_CHANNEL_STREAM = 1
_START_STREAM = 2

# Built at construction and never written after (frozen dataclasses, read-only arrays, the
# full lineup's info builder): a deep copy shares them. (Not the spaces: each has its own
# sampling RNG.) Any other info builder, a failure's, shares itself too (its __deepcopy__).
_SHARED_ATTRIBUTES = (
    "config",
    "formation_spec",
    "scenario",
    "formation",
    "grid",
    "reference",
    "moving",
    "_full_lineup",
    "_full_topology",
    "_full_info_builder",
    "_reference_table",
    "_reference_velocity_table",
    "_free_rows",
)


class VFormationEnv(Perception, ParallelEnv, EzPickle):
    """The parallel env; see the module docstring for its documentation."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "vform_v1",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Scenario = "paper",
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **overrides: Any,
    ) -> None:
        EzPickle.__init__(self, scenario, render_mode, max_cycles, **overrides)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.config = config = EnvConfig.from_overrides(with_max_cycles(overrides, max_cycles))
        # The version these options are (vform_env.vform_v2's DEFAULTS, else v1's layout).
        version = "vform_v2" if (config.reward, config.observation) == ("learning", "v2") else None
        if version is not None:
            self.metadata = {**type(self).metadata, "name": version}
        if not isinstance(scenario, str | Scenario):
            raise ValueError(f"scenario must be a name or a Scenario, got {type(scenario)!r}")
        if isinstance(scenario, str):
            # A named scenario is built for the formation flown (``open`` sizes its map to it).
            scenario = get_scenario(
                scenario, formation=_formation(config, FormationSpec(), config.length_scale)
            )
        self.scenario = scenario
        # The length scale: the option's, else the scenario's (config's *Length scale*).
        self.length_scale = scale = (
            scenario.length_scale if config.length_scale is None else config.length_scale
        )
        if config.length_scale is None and scale != 1.0:
            self.config = config = dataclasses.replace(config, length_scale=scale)
        self.formation_spec = _formation(config, scenario.formation, scale)
        self.formation: Formation = self.formation_spec.build()
        self.noise = self.scenario.noise if config.noise is None else config.noise
        self.grid = self.scenario.grid
        # The V's end pose fitted for the V flown and its r_obs (vform_env.goal_fit).
        self.reference = self.scenario.reference(
            self.formation_spec, config.v_max, config.w_max, obstacle_radius=config.obstacle_radius
        )
        # The reference is tabulated at every control step to its end (below): one far longer
        # than any episode may be (a nominal_speed of 1e-9) would allocate terabytes.
        if self.reference.duration / config.dt > MAX_STEPS:
            raise ValueError(
                f"scenario {scenario.name!r}: its reference takes {self.reference.duration:.3g} s "
                f"at nominal_speed {scenario.nominal_speed:g}, more than MAX_STEPS = {MAX_STEPS} "
                f"control steps of dt = {config.dt:g} s; raise nominal_speed or dt"
            )
        self.max_steps = (
            config.max_steps
            if config.max_steps is not None
            else math.ceil((self.reference.duration + config.extra_time) / config.dt)
        )
        n = self.formation.num_robots
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agent_name_mapping = {name: i for i, name in enumerate(self.possible_agents)}
        self._agent_set = frozenset(self.possible_agents)
        self.start_poses = self.formation.slot_poses(self.reference.sample(0.0))
        check_start_poses(self.grid, self.start_poses, config.robot_radius)
        self._full_lineup = Lineup.of(self.formation_spec)
        self._full_topology = AgentTopology.from_lineup(self._full_lineup)
        self.max_neighbours = self._full_topology.max_neighbours
        self.max_nearby = min(config.max_nearby, n - 1)
        self.moving = MovingSet(self.scenario.moving_obstacles)
        self._failures = FailureSchedule(config.failures, n)
        # Every option in force, none left to the scenario: what the env runs under, as
        # records and model provenance read it (vform_env.config.env_options).
        self.options: EnvConfig = dataclasses.replace(
            config,
            num_robots=int(self.formation_spec.num_robots),
            spacing=float(self.formation_spec.spacing),
            half_angle_deg=float(self.formation_spec.half_angle_deg),
            leader_index=int(self.formation_spec.leader),
            noise=bool(self.noise),
            max_steps=int(self.max_steps),
            length_scale=float(scale),
        )

        # The reference is only ever read at multiples of dt: tabulate it once, up to a
        # horizon past its end, after which it stands still and the last rows repeat.
        rows = math.ceil(self.reference.duration / config.dt) + 2 * config.reference_horizon + 2
        table_times = config.dt * np.arange(rows)
        self._reference_table = self.reference.sample(table_times)
        self._reference_velocity_table = self.reference.velocity(table_times)
        # Infos hand out views of these rows (read-only: nobody may write through them).
        self._reference_table.setflags(write=False)
        self._reference_velocity_table.setflags(write=False)
        self._spaces = built = build_spaces(
            config, self.formation, self.formation_spec.spacing, self.grid, self.max_neighbours
        )
        self._action_space, self._observation_space = built.action, built.observation
        self.state_space, self.arena = built.state, built.arena
        self.obs_size = built.observation.shape[0]
        self.observation_spaces = {a: self._observation_space for a in self.possible_agents}
        self.action_spaces = {a: self._action_space for a in self.possible_agents}
        self._sensors = Sensors(config, n, self.noise)
        terms = REWARD_TERMS[config.reward]
        self._weights = np.array([getattr(config, name) for name in terms])
        self._obs_buffer = np.zeros((n, self.obs_size), dtype=np.float32)
        self._terms_buffer = np.zeros((n, len(terms)))
        self._cell_half = 0.5 * self.grid.resolution
        self._cells_buffer = np.zeros((n, max(config.max_obstacles, config.obs_obstacles), 2))
        self._cells_count = np.zeros(n, dtype=np.int64)
        # The robots' obstacle cells, from caches of the cells around each (same answers).
        self._nearby = NearbyCells(self.grid, n, config.obstacle_filter_radius)
        self._full_info_builder = InfoBuilder(
            self._full_topology,
            self._full_lineup,
            self.max_nearby,
            config.max_obstacles,
            config.max_moving,
            config.reference_horizon,
            terms,
        )
        self._set_lineup(self._full_lineup)
        self._channel = Channel(
            n, self.max_neighbours, config.comm_delay, config.comm_loss, config.comm_burst
        )
        self._rng = np.random.default_rng()
        self._channel_rng = np.random.default_rng()
        self._start_rng = np.random.default_rng()
        # Now if random starts need them, so that copies (a vector env's) share them.
        self._free_rows = self._find_free_rows() if config.random_start > 0 else None
        self._start_row = 0
        self.agents: list[str] = []
        self.world: World | None = None
        self._renderer = None

    # -- PettingZoo API -----------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_space

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Starts an episode with the robots in their slots on the reference: at its start,
        at ``options["start_time"]``, or at a random point (the ``random_start`` option).

        Args:
            seed: Seeds the measurement noise, the sensor faults (bias, dropout), the channel
                and the random start, each its own stream; the same seed replays the same
                episode. An int in ``[0, 2**63 - 1]``, or ``None`` to go on with the streams.
            options: ``None``, or a dict with ``"start_time"``: where on the reference the
                episode starts [s], a number in ``[0, duration)`` rounded to a control step,
                whose slots must all be free (*Starting state* in the module docstring).

        Raises:
            ValueError: A seed that is not such an int, options that are not a dict of known
                keys, or a start time out of range or with a slot in an obstacle.
        """
        start = check_reset_arguments(seed, options, self.reference.duration)
        self._restart(seed, start)
        n = self.formation.num_robots
        observations, infos, _ = self._observe(np.zeros(n, dtype=np.int64), np.zeros(n, bool))
        return observations, infos

    def _restart(self, seed: int | None, start_time: float | None = None) -> None:
        """Everything :meth:`reset` does but sensing: a new world and episode bookkeeping."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            # Its own stream (module docstring, *Communication*): losses do not shift the noise.
            self._channel_rng = np.random.default_rng([seed, _CHANNEL_STREAM])
            self._start_rng = np.random.default_rng([seed, _START_STREAM])
        n = self.formation.num_robots
        row = self._start_row_for(start_time)
        poses = (
            self.start_poses if row == 0 else self.formation.slot_poses(self._reference_table[row])
        )
        self._sensors.reset(self._rng)
        self._nearby.reset()
        self.agents = list(self.possible_agents)
        self.world = World(
            self.grid,
            poses,
            self.config.robot_radius,
            self.config.dt,
            self.config.physics_substeps,
            moving=self.moving,
            start_step=row,
        )
        self._set_lineup(self._full_lineup)
        self._failures.reset()
        self.failed_at = np.full(n, -1, dtype=np.int64)
        self._failed_names: frozenset[str] = frozenset()
        self.steps = 0
        self._start_row = row
        self.time = row * self.config.dt
        self._true_poses = poses.copy()
        self._commands = np.zeros((n, 3))
        self.collisions_total = np.zeros(n, dtype=np.int64)
        self.clipped_total = np.zeros(n, dtype=np.int64)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        if len(self.agents) == len(self.possible_agents):
            commands = action_matrix(actions, self.possible_agents, self._agent_set, self.agents)
        else:  # robots have failed: only the others act; a failed one's action is ignored
            commands = np.zeros((len(self.possible_agents), 3))
            live = [self.agent_name_mapping[a] for a in self.agents]
            if isinstance(actions, dict):
                actions = {a: v for a, v in actions.items() if a not in self._failed_names}
            commands[live] = action_matrix(
                actions, self.agents, frozenset(self.agents), self.agents
            )
        agents = self.agents
        out = self._info_builder.allocate_step()
        reward, done, truncated, gone = self._advance(commands, out, self._obs_buffer)
        observations = dict(zip(self.possible_agents, self._obs_buffer.copy(), strict=True))
        infos = self._info_dicts(out)
        if len(agents) == len(self.possible_agents):
            rewards = dict(zip(agents, reward.tolist(), strict=True))
        else:  # this step's agents only: those alive when it began
            index = self.agent_name_mapping
            rewards = {a: float(reward[index[a]]) for a in agents}
            observations = {a: observations[a] for a in agents}
            infos = {a: infos[a] for a in agents}
        terminations = dict.fromkeys(agents, done)
        truncations = dict.fromkeys(agents, truncated and not done)
        for agent in gone:
            terminations[agent], truncations[agent] = True, False
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _advance(
        self, commands: np.ndarray, out: dict[str, np.ndarray], observations: np.ndarray
    ) -> tuple[np.ndarray, bool, bool, list[str]]:
        """One control step on ``(N, 3)`` checked commands (a failed robot's ignored): the
        observations into ``observations`` ``(N, obs_dim)``, the infos into ``out``
        (:meth:`InfoBuilder.allocate_step`'s arrays, or :meth:`InfoBuilder.allocate`'s of
        every key, the vector env's). The array-native half of :meth:`step`:
        :meth:`_move`, :meth:`_sense`, :meth:`_conclude`, which the vector env
        (:mod:`vform_env.vector`) drives directly (sensing its common case in one batch).

        Returns:
            ``(reward (N,), terminated, truncated, failed)``: ``failed`` names the robots that
            failed on this step; the episode's ``agents`` are updated.
        """
        new, was_clipped, failed_now = self._move(commands)
        terms = self._sense(new, was_clipped, out, observations)
        return self._conclude(terms, failed_now)

    def _move(
        self,
        commands: np.ndarray,
        clipped: np.ndarray | None = None,
        was_clipped: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """The physics half of :meth:`_advance`: clips and applies ``(N, 3)`` commands for one
        control step and fails the robots due. Returns ``(new contacts (N,), was_clipped (N,),
        robots failed now)``; sensing (:meth:`_sense`, or the vector env's batched
        :mod:`vform_env.batched`) and :meth:`_conclude` follow. The vector env may pass the
        clipped commands and ``was_clipped``, computed for all its envs at once."""
        if clipped is None:
            clipped = np.minimum(
                np.maximum(commands, self._spaces.action_low), self._spaces.action_high
            )
            was_clipped = (clipped != commands).any(axis=1)
        self.clipped_total += was_clipped
        new = self.world.advance(clipped, self._true_poses[:, 2])
        self._true_poses = self.world.poses
        self._commands = clipped
        self.steps += 1
        self.time = (self._start_row + self.steps) * self.config.dt
        self.collisions_total += new
        # A robot failing now moved under this step's command; from the next on it is sent 0.
        return new, was_clipped, self._fail_due() if self._failures else []

    def _conclude(
        self, terms: np.ndarray, failed_now: list[int]
    ) -> tuple[np.ndarray, bool, bool, list[str]]:
        """The end of :meth:`_advance` from the sensed reward terms: its return value."""
        reward = -(terms @ self._weights)
        done = self._at_goal()
        truncated = self.steps >= self.max_steps
        gone = [self.possible_agents[i] for i in failed_now]
        if gone:
            self._failed_names = self._failed_names | set(gone)
            self.agents = [a for a in self.agents if a not in self._failed_names]
        if done or truncated:
            self.agents = []
        return reward, done, truncated, gone

    # -- starting state -------------------------------------------------------------------
    def _start_row_for(self, start_time: float | None) -> int:
        """The reference row an episode starts at: ``start_time``'s (checked), else a random
        free one with probability ``random_start`` (drawn from its own stream), else 0."""
        if start_time is not None:
            row = round(start_time / self.config.dt)
            if row and row not in self._free_rows_set():
                raise ValueError(
                    f"reset options start_time={start_time!r}: a slot of the V is outside the "
                    "map or in an obstacle there; choose another time"
                )
            return row
        chance = self.config.random_start
        if chance == 0 or self._start_rng.random() >= chance:
            return 0
        rows = self.free_start_rows
        return int(rows[self._start_rng.integers(len(rows))])

    @property
    def free_start_rows(self) -> np.ndarray:
        """``(R,)`` the control steps ``k`` before the reference's end at which every slot of
        the V (laid out on the reference's pose at ``k dt``) is inside the map and clear of
        obstacles: where an episode may start (worked out once, read-only)."""
        if self._free_rows is None:
            self._free_rows = self._find_free_rows()
        return self._free_rows

    def _find_free_rows(self) -> np.ndarray:
        rows = np.arange(max(math.ceil(self.reference.duration / self.config.dt), 1))
        slots = self.formation.slot_poses_along(self._reference_table[rows])
        points = slots[:, :, :2].reshape(-1, 2)
        free = self.grid.contains(points) & (
            self.grid.clearance(points, self.config.robot_radius) > 0
        )
        ok = free.reshape(len(rows), -1).all(axis=1)
        ok[0] = True  # the start itself was checked at construction
        found = rows[ok]
        found.setflags(write=False)
        return found

    def _free_rows_set(self) -> frozenset[int]:
        return frozenset(self.free_start_rows.tolist())

    # -- failures -------------------------------------------------------------------------
    def _set_lineup(self, lineup: Lineup) -> None:
        """Flies ``lineup`` from now on: its topology, and infos in its terms."""
        self.lineup = lineup
        if lineup is self._full_lineup:
            self.topology, self._info_builder = self._full_topology, self._full_info_builder
            return
        self.topology = AgentTopology.from_lineup(lineup, self.max_neighbours)
        cfg = self.config
        self._info_builder = InfoBuilder(
            self.topology,
            lineup,
            self.max_nearby,
            cfg.max_obstacles,
            cfg.max_moving,
            cfg.reference_horizon,
            REWARD_TERMS[cfg.reward],
        )

    def _fail_due(self) -> list[int]:
        """Fails the robots whose time has come (at the end of the step that reaches it) and
        re-forms the V of the others; returns their indices."""
        failed = []
        for robot, mode in self._failures.due(self.time):
            self.world.fail(robot, mode)
            self.failed_at[robot] = self.steps
            failed.append(robot)
        if failed:
            self._set_lineup(Lineup.of(self.formation_spec, ~self.world.failed))
            self._channel.relink(self.topology.slot_owner)
        return failed

    # -- true state for metrics -------------------------------------------------------------
    @property
    def moving_obstacle_positions(self) -> np.ndarray:
        """``(M, 2)`` every moving obstacle's centre now (a copy)."""
        return self.moving.state(self.time)[0]

    @property
    def moving_obstacle_radius(self) -> np.ndarray:
        """``(M,)`` their radii (a copy)."""
        return self.moving.radius.copy()

    @property
    def neighbour_age(self) -> np.ndarray:
        """``(N, M)`` the age of what each robot holds of each neighbour slot (a copy)."""
        return self._neighbour_age.copy()

    @property
    def true_poses(self) -> np.ndarray:
        """``(N, 3)`` true poses now (a copy)."""
        return self._true_poses.copy()

    @property
    def measured_poses(self) -> np.ndarray:
        """``(N, 3)`` the poses the agents were last given (a copy)."""
        return self._measured.copy()

    @property
    def targets(self) -> np.ndarray:
        """``(N, 3)`` each robot's desired pose now, from the true state (a copy)."""
        return self._targets.copy()

    @property
    def commands(self) -> np.ndarray:
        """``(N, 3)`` the last applied (clipped) body-frame commands (a copy)."""
        return self._commands.copy()

    @property
    def info_layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """``{key: (shape, dtype)}`` of every agent's infos (the module docstring's table)."""
        return dict(self._info_builder.layout)

    def state(self) -> np.ndarray:
        """Global state ``(6 N,)`` float32: true poses, then targets, positions clipped to
        the arena and headings wrapped (the module docstring's *State*).

        Raises:
            RuntimeError: Before the first ``reset()``.
        """
        self._check_reset("state")
        poses = np.concatenate((self._true_poses, self._targets))
        x0, x1, y0, y1 = self.arena
        np.clip(poses[:, 0], x0, x1, out=poses[:, 0])
        np.clip(poses[:, 1], y0, y1, out=poses[:, 1])
        poses[:, 2] = wrap_to_pi(poses[:, 2])
        return poses.ravel().astype(np.float32)

    # -- rendering ------------------------------------------------------------------------
    def _check_reset(self, what: str) -> None:
        if getattr(self, "_true_poses", None) is None:
            raise RuntimeError(f"{what}() called before reset()")

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        self._check_reset("render")
        if self._renderer is None:
            self._renderer = Renderer(self.grid, self.reference.poses[:, :2])
        frame = self._renderer.frame(
            self._true_poses,
            self._targets,
            self.config.robot_radius,
            moving=self.moving_obstacle_positions,
            moving_radius=self.moving.radius,
            failed=self.world.failed,
            hidden=~self.world.visible,
        )
        if self.render_mode == "human":
            self._renderer.show(frame, self.metadata["render_fps"])
            return None
        return frame

    # -- copying (pickling is EzPickle's: see the module docstring) ------------------------
    def __deepcopy__(self, memo: dict) -> VFormationEnv:
        """A branch of this env: same state now, bit-identical steps for the same actions."""
        clone = object.__new__(type(self))
        memo[id(self)] = clone
        for name in _SHARED_ATTRIBUTES:
            shared = getattr(self, name)
            memo[id(shared)] = shared
        for name, value in self.__dict__.items():
            # A window or surface is not state (nor copyable): the copy opens its own.
            setattr(clone, name, None if name == "_renderer" else copy.deepcopy(value, memo))
        return clone

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
