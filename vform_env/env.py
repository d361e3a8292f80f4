"""V-formation of omnidirectional robots among grid obstacles — a PettingZoo parallel env.

| Import             | ``from vform_env import vform_v0; env = vform_v0.parallel_env()`` |
|--------------------|--------------------------------------------------------------------|
| Actions            | Continuous                                                         |
| Parallel API       | Yes (``vform_v0.env()`` is the AEC form, ``raw_env()`` unwrapped)  |
| Agents             | ``robot_0 ... robot_{N-1}`` (N = 5 by default, leader ``robot_2``) |
| Action shape       | ``(3,)``                                                           |
| Action values      | ``Box([-v_max, -v_max, -w_max], [v_max, v_max, w_max])``          |
| Observation shape  | ``(9 + 4 M + 3 K + 3,)`` = ``(44,)`` by default (M = 2, K = 8)      |
| Observation values | ``(-inf, inf)``, float32                                           |

A V of omnidirectional robots tracks a reference path on an occupancy-grid map (the paper's
hierarchical virtual-leader task). The physical leader tracks the reference; every follower
tracks its *virtual leader* (its parent in the layered topology of
:mod:`vform_model.formation`) at a fixed offset in the parent's body frame. Robots are discs
simulated with pymunk (:mod:`vform_env.world`): they really collide with obstacle cells and
with each other, and every collision is counted.

Observations
------------
Every agent gets the same fixed-size float32 vector, built from *measured* poses (true pose
plus Gaussian noise when ``noise`` is on). Body frame = the robot's measured pose.

* ``[0:3]`` own last applied command ``[vx, vy, w]`` (body frame) [map units/s, rad/s];
* ``[3:6]`` error to its target: target position minus own position in the body frame,
  then the wrapped heading error ``theta_target - theta`` [map units, rad];
* ``[6:9]`` the target's motion in the body frame: the leader gets its reference velocity,
  a follower its parent's last command ``[vx, vy, w]``;
* ``[9 : 9+4M]`` M neighbour slots (topology parent and children, parent first):
  ``[dx, dy, dtheta, mask]``, relative pose in the body frame; zeros and mask 0 when empty;
* ``[9+4M : 9+4M+3K]`` the K nearest obstacle-cell centres within ``obs_radius``, nearest
  first: ``[dx, dy, mask]`` in the body frame; zeros and mask 0 as padding;
* last 3: role ``[is_leader, branch (+1 left, -1 right, 0 leader), layer / max_layer]``.

A robot's *target* is what its errors are measured against: the reference pose at the
current time for the leader; for a follower, its parent's pose composed with the follower's
offset in the parent's frame, with the parent's heading.

Infos
-----
``infos[agent]`` carries structured data so that no controller slices observations:
``pose`` (measured, ``(3,)``), ``neighbours`` (names, parent first), ``neighbour_poses``
(measured, ``(M_i, 3)``), ``obstacles`` (``(m, 2)`` world centres of the nearest
``max_obstacles`` occupied cells within ``obstacle_filter_radius`` of the measured position),
``nearby`` (names of the other robots within ``sensing_radius``, nearest first) and
``nearby_poses`` (their measured poses, ``(k, 3)``),
``layer``, ``parent`` (name or ``None``), ``offset`` (target offset in the parent's frame,
``(2,)``), ``formation_offset`` (slot in the leader's frame), ``reference`` (the leader's
reference poses at ``t, t + dt, ..., t + H dt``, ``(H + 1, 3)``), ``reference_velocity``
(``(H + 1, 3)`` body-frame ``[v, 0, w]``), ``time`` [s], ``reward_terms`` (dict, see below),
``collisions`` (new contacts this step), ``collisions_total``, ``action_clipped`` (bool) and
``clipped_actions`` (count so far).

Actions
-------
A body-frame velocity command ``[vx, vy, w]``: a numpy array of floats or ints, or a list /
tuple of three real numbers. Finite values outside the box, however large (``1e308``), are
clipped to it and counted in ``infos``. Anything else raises ``ValueError`` naming the agent
and what is wrong, before anything moves: NaN / inf, a value too large for a float64
(``10**400``), strings, bytes, booleans, complex numbers, ``None``, object arrays, masked
arrays (whose mask would be silently dropped), a wrong or ragged shape, an unknown or a
missing agent.

Rewards
-------
``reward_i = -(formation * f_i + consensus * c_i + obstacle * o_i + effort * e_i +
collision * k_i)`` where the weights are config fields and the terms
(:func:`vform_env.rewards.stage_terms`, evaluated on the true state) are listed per agent in
``infos[agent]["reward_terms"]``: squared target error, consensus mismatch with topology
neighbours, capped log barrier to nearby obstacle cells, ``|v|^2``, new collisions.

Termination and truncation
--------------------------
Every agent terminates when the formation reaches the goal: the reference has ended, the
leader is within ``goal_tolerance`` of the goal and every follower within ``slot_tolerance``
of its target, all on the true state (:func:`vform_model.rules.formation_at_goal`, the rule
the metrics score runs by too). Every agent is truncated after ``max_steps`` control steps.

Arguments
---------
``vform_v0.parallel_env(scenario="paper", render_mode=None, **overrides)`` (and ``env``,
``raw_env``, which take the same arguments): ``scenario`` is a
registry name (:func:`vform_env.scenarios.names`) or a :class:`vform_env.scenario.Scenario`;
``render_mode`` is ``None``, ``"rgb_array"`` or ``"human"`` (a pygame window); ``overrides``
are :class:`vform_env.config.EnvConfig` fields (``num_robots``, ``max_steps``, ``noise``,
reward weights, ...). Unknown or invalid overrides raise ``ValueError`` at construction.

The true state is available for metrics through :attr:`VFormationEnv.true_poses`,
:attr:`VFormationEnv.targets` and :meth:`VFormationEnv.state`.

Copying and pickling
--------------------
``copy.deepcopy(env)`` *branches* the episode: the copy has the same poses, velocities,
contacts and collision counts, noise RNG state, step count and last observation, and for the
same actions its next steps return bit-identical observations, rewards and infos. The two
share nothing mutable (the map, scenario, reference and config are immutable and shared);
stepping either leaves the other as it was. A copy rebuilds the physics and replays at most
about a thousand control steps of it (:mod:`vform_env.world` says why and when more): a few
to about 20 milliseconds. A render window is not copied: the copy opens its own when it
first renders.

``pickle`` (and ``copy.copy``) follow PettingZoo's ``EzPickle`` convention instead: they
rebuild the env from its constructor arguments only, so the result has the same
configuration but is un-reset; call ``reset()`` on it (the same seed replays the same
episode). This is what vectorised envs that ship envs to worker processes rely on.

Version history
---------------
* v0: the first version (spaces, observations, infos, rewards and termination as above,
  pymunk physics); then, still v0 as valid inputs give the same results: actions checked
  before anything moves (bad ones raise ``ValueError`` naming the agent, huge finite ones
  are clipped and counted), ``copy.deepcopy`` branching an episode, and config limits
  (``MAX_*`` / ``MIN_DT``, the tunnelling bound, ``obs_radius`` and ``safety_radius`` at
  most ``obstacle_filter_radius``: :mod:`vform_env.config`). Four options took the
  controller's names for the quantities both have: ``local_radius`` is
  ``obstacle_filter_radius``, ``local_obstacles`` is ``max_obstacles``, ``barrier_inner``
  is ``obstacle_radius`` and ``barrier_outer`` is ``safety_radius`` (a saved model's
  ``train.json`` with the old names is read under the new ones).
"""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from vform_env.actions import action_matrix
from vform_env.agents import AgentTopology, check_start_poses
from vform_env.config import EnvConfig
from vform_env.observation import fill_observations, nearby_robots
from vform_env.render import Renderer
from vform_env.rewards import TERM_NAMES, stage_terms
from vform_env.scenario import Scenario
from vform_env.scenarios import get_scenario
from vform_env.world import World
from vform_model.formation import Formation, FormationSpec
from vform_model.rules import formation_at_goal

__all__ = ["VFormationEnv"]

# Built at construction and never written after (frozen dataclasses, read-only arrays, and
# the topology's static infos, only ever merged into fresh dicts): a deep copy shares them.
_SHARED_ATTRIBUTES = (
    "config",
    "formation_spec",
    "scenario",
    "formation",
    "grid",
    "reference",
    "topology",
    "_reference_table",
    "_reference_velocity_table",
)


class VFormationEnv(ParallelEnv, EzPickle):
    """The parallel env; see the module docstring for its documentation."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "vform_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self, scenario: str | Scenario = "paper", render_mode: str | None = None, **overrides: Any
    ) -> None:
        EzPickle.__init__(self, scenario, render_mode, **overrides)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.config = config = EnvConfig.from_overrides(overrides)
        if not isinstance(scenario, str | Scenario):
            raise ValueError(f"scenario must be a name or a Scenario, got {type(scenario)!r}")
        base = FormationSpec() if isinstance(scenario, str) else scenario.formation
        self.formation_spec = FormationSpec(
            num_robots=base.num_robots if config.num_robots is None else config.num_robots,
            spacing=base.spacing if config.spacing is None else config.spacing,
            half_angle_deg=base.half_angle_deg
            if config.half_angle_deg is None
            else config.half_angle_deg,
            leader_index=base.leader_index if config.leader_index is None else config.leader_index,
        )
        # A named scenario is built for the formation flown (``open`` sizes its map to it).
        self.scenario = (
            get_scenario(scenario, formation=self.formation_spec)
            if isinstance(scenario, str)
            else scenario
        )
        self.formation: Formation = self.formation_spec.build()
        self.noise = self.scenario.noise if config.noise is None else config.noise
        self.grid = self.scenario.grid
        self.reference = self.scenario.reference(self.formation_spec, config.v_max, config.w_max)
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
        self.topology = AgentTopology.from_formation(self.formation, self.possible_agents)
        self.max_neighbours = self.topology.max_neighbours

        bound = np.array([config.v_max, config.v_max, config.w_max], dtype=np.float32)
        self._action_space = spaces.Box(-bound, bound, dtype=np.float32)
        self._action_low = -bound.astype(float)
        self._action_high = bound.astype(float)
        self.obs_size = 9 + 4 * self.max_neighbours + 3 * config.obs_obstacles + 3
        self._observation_space = spaces.Box(-np.inf, np.inf, (self.obs_size,), dtype=np.float32)
        self.observation_spaces = {a: self._observation_space for a in self.possible_agents}
        self.action_spaces = {a: self._action_space for a in self.possible_agents}
        self._sigma = np.array(
            [config.sigma_pos, config.sigma_pos, np.deg2rad(config.sigma_theta_deg)]
        )
        self._weights = np.array([getattr(config, name) for name in TERM_NAMES])
        self._obs_buffer = np.zeros((n, self.obs_size), dtype=np.float32)
        self._terms_buffer = np.zeros((n, len(TERM_NAMES)))
        self._nearby_index = np.zeros((n, n - 1), dtype=np.int64)
        self._cells_buffer = np.zeros((n, max(config.max_obstacles, config.obs_obstacles), 2))
        self._cells_count = np.zeros(n, dtype=np.int64)
        self._nearby_count = np.zeros(n, dtype=np.int64)
        # The env only ever asks for the reference at multiples of dt: tabulate it once, up
        # to a horizon past its end, after which it stands still and the last rows repeat.
        rows = math.ceil(self.reference.duration / config.dt) + 2 * config.reference_horizon + 2
        table_times = config.dt * np.arange(rows)
        self._reference_table = self.reference.sample(table_times)
        self._reference_velocity_table = self.reference.velocity(table_times)
        # Infos hand out views of these: nobody may write through them.
        self._reference_table.setflags(write=False)
        self._reference_velocity_table.setflags(write=False)
        self._rng = np.random.default_rng()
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
        """Starts an episode with the robots in their slots at the reference's start.

        Args:
            seed: Seeds the measurement noise; the same seed replays the same episode.
            options: Accepted for API compatibility and ignored: the scenario fixes the start.
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        n = self.formation.num_robots
        self.agents = list(self.possible_agents)
        self.world = World(
            self.grid,
            self.start_poses,
            self.config.robot_radius,
            self.config.dt,
            self.config.physics_substeps,
        )
        self.steps = 0
        self.time = 0.0
        self._true_poses = self.start_poses.copy()
        self._commands = np.zeros((n, 3))
        self.collisions_total = np.zeros(n, dtype=np.int64)
        self.clipped_total = np.zeros(n, dtype=np.int64)
        new = np.zeros(n, dtype=np.int64)
        observations, infos, _ = self._observe(new, np.zeros(n, dtype=bool))
        return observations, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        commands = action_matrix(actions, self.possible_agents, self._agent_set, self.agents)
        clipped = np.minimum(np.maximum(commands, self._action_low), self._action_high)
        was_clipped = (clipped != commands).any(axis=1)
        self.clipped_total += was_clipped
        contacts = self.world.step(clipped, self._true_poses[:, 2])
        self._true_poses = self.world.poses
        self._commands = clipped
        self.steps += 1
        self.time = self.steps * self.config.dt
        new = contacts.obstacle + contacts.robot
        self.collisions_total += new
        observations, infos, terms = self._observe(new, was_clipped)
        reward = -(terms @ self._weights)
        done = self._at_goal()
        truncated = self.steps >= self.max_steps
        agents = self.agents
        rewards = dict(zip(agents, reward.tolist(), strict=True))
        terminations = dict.fromkeys(agents, done)
        truncations = dict.fromkeys(agents, truncated and not done)
        if done or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    # -- observations, reward terms, infos -----------------------------------------------
    def _measure(self) -> np.ndarray:
        if not self.noise:
            return self._true_poses.copy()
        return self._true_poses + self._rng.standard_normal(self._true_poses.shape) * self._sigma

    def _observe(
        self, new_collisions: np.ndarray, was_clipped: np.ndarray
    ) -> tuple[dict, dict, np.ndarray]:
        """Senses the state just reached (by a reset or a step): the targets, then from them
        the observations, the reward terms and the infos."""
        cfg = self.config
        measured = self._measured = self._measure()
        k = min(self.steps, len(self._reference_table) - cfg.reference_horizon - 1)
        reference = self._reference_table[k : k + cfg.reference_horizon + 1]
        reference_velocity = self._reference_velocity_table[k : k + cfg.reference_horizon + 1]
        self._targets = self.formation.virtual_leader_targets(self._true_poses, reference[0])
        cells, counts = self._cells_buffer, self._cells_count
        self.grid.nearest_cells_into(measured[:, :2], cfg.obstacle_filter_radius, cells, counts)
        cells = cells.copy()  # infos hand out views of it: each step gets its own
        observations = self._observations(measured, reference[0], reference_velocity[0], cells)
        terms = self._reward_terms(cells, new_collisions)
        infos = self._infos(
            measured, reference, reference_velocity, cells, terms, new_collisions, was_clipped
        )
        return observations, infos, terms

    def _observations(
        self,
        measured: np.ndarray,
        reference_pose: np.ndarray,
        reference_velocity: np.ndarray,
        cells: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Every agent's observation vector, from what it measures (targets included)."""
        cfg, f, topology = self.config, self.formation, self.topology
        fill_observations(
            measured,
            f.virtual_leader_targets(measured, reference_pose),
            self._commands,
            f.leader,
            f.parent,
            reference_pose,
            reference_velocity,
            topology.slot_owner,
            cells,
            self._cells_count,
            cfg.obs_obstacles,
            cfg.obs_radius,
            topology.role,
            self._obs_buffer,
        )
        return dict(zip(self.possible_agents, self._obs_buffer.copy(), strict=True))

    def _reward_terms(self, cells: np.ndarray, new_collisions: np.ndarray) -> np.ndarray:
        """``(N, len(TERM_NAMES))`` the reward's terms, evaluated on the true state.

        The cells are the ones found around the measured position (what the robot knows),
        but their distances are measured from the true one.
        """
        cfg, topology = self.config, self.topology
        stage_terms(
            self._true_poses,
            self._targets,
            topology.edges,
            topology.edge_distance,
            cells,
            self._cells_count,
            self._commands,
            new_collisions,
            cfg.obstacle_radius,
            cfg.safety_radius,
            self._terms_buffer,
        )
        return self._terms_buffer

    def _infos(
        self,
        measured: np.ndarray,
        reference: np.ndarray,
        reference_velocity: np.ndarray,
        cells: np.ndarray,
        terms: np.ndarray,
        new_collisions: np.ndarray,
        was_clipped: np.ndarray,
    ) -> dict[str, dict]:
        """Every agent's infos (the module docstring lists them)."""
        cfg, topology = self.config, self.topology
        term_rows = terms.tolist()
        local = np.minimum(self._cells_count, cfg.max_obstacles).tolist()
        neighbour_poses = measured[topology.slot_source]
        collisions, totals = new_collisions.tolist(), self.collisions_total.tolist()
        clipped, clip_totals = was_clipped.tolist(), self.clipped_total.tolist()
        dynamic = {
            "reference": reference,
            "reference_velocity": reference_velocity,
            "time": self.time,
        }
        order, sensed = self._nearby_index, self._nearby_count
        nearby_robots(measured, cfg.sensing_radius, order, sensed)
        names = self.possible_agents
        infos = {}
        for i, (agent, count) in enumerate(zip(names, sensed.tolist(), strict=True)):
            near = order[i, :count]
            infos[agent] = {
                **topology.static_infos[i],
                **dynamic,
                "pose": measured[i],
                "neighbour_poses": neighbour_poses[i, : topology.neighbour_counts[i]],
                "obstacles": cells[i, : local[i]],
                "nearby": tuple([names[j] for j in near.tolist()]),
                "nearby_poses": measured[near],
                "reward_terms": dict(zip(TERM_NAMES, term_rows[i], strict=True)),
                "collisions": collisions[i],
                "collisions_total": totals[i],
                "action_clipped": clipped[i],
                "clipped_actions": clip_totals[i],
            }
        return infos

    def _at_goal(self) -> bool:
        """The termination rule (:func:`vform_model.rules.formation_at_goal`) now."""
        cfg, reference = self.config, self.reference
        return bool(
            formation_at_goal(
                self._true_poses,
                self._targets,
                self.time,
                self.formation.leader,
                reference.poses[-1, :2],
                reference.duration,
                cfg.goal_tolerance,
                cfg.slot_tolerance,
            )
        )

    # -- true state for metrics -------------------------------------------------------------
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

    def state(self) -> np.ndarray:
        """Global state: true poses then targets, flattened, float32."""
        return np.concatenate((self._true_poses.ravel(), self._targets.ravel())).astype(np.float32)

    # -- rendering ------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = Renderer(self.grid, self.reference.poses[:, :2])
        frame = self._renderer.frame(self._true_poses, self._targets, self.config.robot_radius)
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
