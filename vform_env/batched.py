"""The vector env's sensing of many envs at once: one compiled pass over the batch.

:meth:`vform_env.perception.Perception._sense` senses one env with a dozen small numpy and
numba calls; at the env's size their per-call cost, not arithmetic, is the step's cost, and
a vector env pays it once per env. :class:`BatchSensing` does the same work for every env
of a :class:`vform_env.vector.VectorVFormationEnv` that is in the *common case* with one
call of each kernel over the whole batch:

* the env shares the first env's config, map, V and reference (the vector env's copies do);
* its channel is ideal (no delay, no loss), its sensors drop no measurement, and it senses
  no moving obstacles (none in the scenario, or ``max_moving = 0``);
* no robot has failed (nor fails on this step), and it is past its reset.

Every other env, and every reset, is sensed by :meth:`Perception._sense` as before. The
results are the same bits: each env still draws its noise from its own generator, in the
same order (one ``(N, 3)`` standard normal draw per step), the arithmetic is the same
element-wise numpy and the same compiled functions (:func:`targets_from_parents`,
:func:`fill_observations` or :func:`fill_observations_v2`, :func:`stage_terms` or
:func:`learning_terms`, :func:`fill_nearby`, the map's nearest-cell search), and the env's
state (measured poses, targets, message ages, the channel's held messages) is left as
:meth:`Perception._sense` leaves it
(``tests/vform_env/test_vector_env.py`` checks the outputs bit for bit).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np

from vform_env.channel import deliver_at_once
from vform_env.gridcache import NearbyCells
from vform_env.infos import fill_nearby
from vform_env.observation import fill_observations, fill_observations_v2, targets_from_parents
from vform_env.rewards import learning_terms, stage_terms

if TYPE_CHECKING:
    from vform_env.env import VFormationEnv

__all__ = ["BatchSensing"]

_ZERO_INFOS = (
    "measurement_age",
    "neighbour_age",
    "moving_position",
    "moving_velocity",
    "moving_radius",
    "moving_mask",
)


@numba.njit(cache=True)
def _sense_kernel(
    true,
    measured,
    commands,
    new,
    ref_index,
    ref_table,
    vel_table,
    parent,
    relative,
    leader,
    owner,
    edges,
    edge_distance,
    role,
    cells,
    counts,
    obs_obstacles,
    obs_radius,
    moving_position,
    moving_velocity,
    moving_radius,
    moving_mask,
    obs_moving,
    ages,
    obs_ages,
    low,
    high,
    obstacle_radius,
    safety_radius,
    sensing_radius,
    visible,
    targets,
    held_pose,
    held_command,
    obs_targets,
    terms,
    obs,
    nearby_index,
    nearby_mask,
    nearby_poses,
    layout_v2,
    learning,
    cell_half,
    sectors,
    obs_robots,
    robot_radius,
    spacing,
    bound,
    tracking_scale,
    clearance_margin,
    rays,
):
    """:meth:`Perception._sense`'s compiled calls for every env ``b`` of the batch (the
    leading axis of every array but the V's and the reference's tables), in its order."""
    n = true.shape[1]
    parent_poses = np.empty((n, 3))
    for b in range(true.shape[0]):
        k = ref_index[b]
        # The true targets: a copy of the true poses, then each parent's (numpy's
        # true_poses[parent] reads the last row for parent -1, which is never used).
        for i in range(n):
            p = parent[i] if parent[i] >= 0 else n - 1
            for c in range(3):
                parent_poses[i, c] = true[b, p, c]
                targets[b, i, c] = true[b, i, c]
        targets_from_parents(parent_poses, parent, relative, leader, ref_table[k], targets[b])
        # The ideal channel: every link holds what its sender sent now (zeros: empty slot).
        deliver_at_once(owner, measured[b], commands[b], held_pose[b], held_command[b])
        for i in range(n):
            for c in range(3):
                obs_targets[b, i, c] = measured[b, i, c]
        targets_from_parents(
            held_pose[b, :, 0], parent, relative, leader, ref_table[k], obs_targets[b]
        )
        fill_nearby(
            measured[b],
            visible,
            sensing_radius,
            nearby_index[b],
            nearby_mask[b],
            nearby_poses[b],
        )
        if layout_v2:
            fill_observations_v2(
                measured[b],
                obs_targets[b],
                commands[b],
                held_pose[b, :, 0],
                held_command[b, :, 0],
                parent,
                ref_table[k],
                vel_table[k],
                owner,
                held_pose[b],
                cells[b],
                counts[b],
                cell_half,
                sectors,
                obs_radius,
                nearby_index[b],
                nearby_poses[b],
                obs_robots,
                sensing_radius,
                moving_position,
                moving_velocity,
                moving_radius,
                moving_mask,
                obs_moving,
                ages[b],
                obs_ages,
                role,
                robot_radius,
                spacing,
                bound,
                low,
                high,
                obs[b],
                rays,
            )
        else:
            fill_observations(
                measured[b],
                obs_targets[b],
                commands[b],
                held_pose[b, :, 0],
                held_command[b, :, 0],
                parent,
                ref_table[k],
                vel_table[k],
                owner,
                held_pose[b],
                cells[b],
                counts[b],
                obs_obstacles,
                obs_radius,
                moving_position,
                moving_velocity,
                moving_radius,
                moving_mask,
                obs_moving,
                ages[b],
                obs_ages,
                role,
                low,
                high,
                obs[b],
            )
        if learning:
            learning_terms(
                true[b],
                targets[b],
                cells[b],
                counts[b],
                cell_half,
                moving_position,
                moving_radius,
                moving_mask,
                nearby_index[b],
                commands[b],
                bound,
                new[b],
                robot_radius,
                tracking_scale,
                clearance_margin,
                terms[b],
            )
        else:
            stage_terms(
                true[b],
                targets[b],
                edges,
                edge_distance,
                cells[b],
                counts[b],
                commands[b],
                new[b],
                obstacle_radius,
                safety_radius,
                terms[b],
            )


class BatchSensing:
    """Senses the common-case envs of a vector env in one pass (module docstring).

    Args:
        template: The vector env's first env: the config, map, V and reference the batched
            envs share.
        batch: B, the vector env's envs.
    """

    def __init__(self, template: VFormationEnv, batch: int) -> None:
        env = self.template = template
        cfg = env.config
        n = env.formation.num_robots
        lineup, topology = env._full_lineup, env._full_topology
        self.parent = np.ascontiguousarray(lineup.parent, dtype=np.int64)
        self.relative = np.ascontiguousarray(lineup.relative, dtype=np.float64)
        self.leader = int(lineup.leader)
        self.owner = np.ascontiguousarray(topology.slot_owner, dtype=np.int64)
        self.valid = self.owner >= 0
        self.edges = topology.edges
        self.edge_distance = topology.edge_distance
        self.role = topology.role
        self.action_low = env._spaces.action_low
        self.action_high = env._spaces.action_high
        self.low = env._spaces.observation_low
        self.high = env._spaces.observation_high
        self.layout = env._full_info_builder.layout
        self.constants = env._full_info_builder.constants
        self.reward_keys = env._full_info_builder.reward_keys
        self.cell_half = env._cell_half
        self.spacing = env.formation_spec.spacing
        self.cell_slots = env._cells_buffer.shape[1]
        # Robot j of row b is point b N + j of the cell lists, made when the whole batch first
        # senses together (a batch of a cycling vector env may never).
        self.points = batch * n
        self.nearby: NearbyCells | None = None
        self.obstacle_slots = np.arange(cfg.max_obstacles)
        p = cfg.max_moving
        self.moving = (np.zeros((n, p, 2)), np.zeros((n, p, 2)), np.zeros((n, p)))
        self.moving += (np.zeros((n, p), dtype=bool),)
        self.visible = np.ones(n, dtype=bool)
        self.sigma = env._sensors._sigma
        self.horizon = np.arange(cfg.reference_horizon + 1)
        # Every env's channel keeps its held messages in rows of these (Channel.use_storage),
        # so that one assignment per step updates them all.
        m = self.owner.shape[1]
        self.held_pose = np.zeros((batch, n, m, 3))
        self.held_command = np.zeros((batch, n, m, 3))
        self.held_step = np.zeros((batch, n, m), dtype=np.int64)

    def adopt(self, env: VFormationEnv, k: int) -> bool:
        """Whether ``env`` (env ``k`` of the vector env) can ever be sensed here; if so, its
        channel's held messages move into row ``k`` of this batch's storage."""
        t = self.template
        ok = (
            env.config is t.config
            and env.grid is t.grid
            and env._full_lineup is t._full_lineup
            and env._full_info_builder is t._full_info_builder
            and env._reference_table is t._reference_table
            and env._reference_velocity_table is t._reference_velocity_table
            and env._channel.ideal
            and env._sensors._dropout == 0.0
            and env._sensors.noise == t._sensors.noise
            and not (len(env.moving) and env.config.max_moving)
            and np.array_equal(env._spaces.action_low, self.action_low)
            and np.array_equal(env._spaces.action_high, self.action_high)
            and np.array_equal(env._spaces.observation_low, self.low)
            and np.array_equal(env._spaces.observation_high, self.high)
        )
        if ok:
            env._channel.use_storage(self.held_pose[k], self.held_command[k], self.held_step[k])
        return ok

    def sense(
        self,
        envs: list[VFormationEnv],
        rows: np.ndarray | slice,
        true: np.ndarray,
        commands: np.ndarray,
        new: np.ndarray,
        was_clipped: np.ndarray,
        observations: np.ndarray,
        infos: dict[str, np.ndarray],
    ) -> np.ndarray:
        """Senses ``envs`` (rows ``rows`` of the vector env, just moved by
        :meth:`VFormationEnv._move`) into ``observations`` ``(B, N, D)`` and ``infos``
        ``{key: (B, N, ...)}``; returns their reward terms ``(S, N, len(TERM_NAMES))``.

        Args:
            envs: The S envs, in row order.
            rows: Their rows (a slice of all B when S = B).
            true: ``(S, N, 3)`` their true poses now.
            commands: ``(S, N, 3)`` their applied commands.
            new: ``(S, N)`` contacts begun this step.
            was_clipped: ``(S, N)`` bool, whether each action was clipped.
        """
        cfg = self.template.config
        s, n = true.shape[:2]
        template = envs[0]._sensors
        if template.noise:
            noise = np.empty((s, n, 3))
            for j, env in enumerate(envs):
                env._rng.standard_normal(out=noise[j])
            measured = true + noise * self.sigma
        else:
            measured = true.copy()
        if template._biased:
            measured += np.stack([env._sensors._bias for env in envs])
        cells = np.zeros((s, n, self.cell_slots, 2))
        counts = np.zeros((s, n), dtype=np.int64)
        points = measured[:, :, :2].reshape(s * n, 2)
        if s * n == self.points:
            if self.nearby is None:
                self.nearby = NearbyCells(envs[0].grid, self.points, cfg.obstacle_filter_radius)
            self.nearby.query(points, cells.reshape(s * n, -1, 2), counts.reshape(-1))
        else:
            envs[0].grid.nearest_cells_into(
                points, cfg.obstacle_filter_radius, cells.reshape(s * n, -1, 2), counts.reshape(-1)
            )
        steps = np.array([env.steps for env in envs], dtype=np.int64)
        rows_now = steps + np.array([env._start_row for env in envs], dtype=np.int64)
        last = len(envs[0]._reference_table) - cfg.reference_horizon - 1
        ref_index = np.minimum(rows_now, last)
        m = self.owner.shape[1]
        ages = np.zeros((s, n, m), dtype=np.int64)
        targets = np.empty((s, n, 3))
        obs_targets = np.empty((s, n, 3))
        terms = np.empty((s, n, len(self.reward_keys)))
        obs = (
            observations
            if isinstance(rows, slice)
            else np.empty((s, *observations.shape[1:]), observations.dtype)
        )
        held_pose, held_command = self.held_pose[rows], self.held_command[rows]
        nearby = [np.empty((s, *infos[key].shape[1:]), infos[key].dtype) for key in _NEARBY]
        _sense_kernel(
            true,
            measured,
            commands,
            new,
            ref_index,
            envs[0]._reference_table,
            envs[0]._reference_velocity_table,
            self.parent,
            self.relative,
            self.leader,
            self.owner,
            self.edges,
            self.edge_distance,
            self.role,
            cells,
            counts,
            cfg.obs_obstacles,
            cfg.obs_radius,
            *self.moving,
            cfg.obs_moving,
            ages,
            cfg.obs_ages,
            self.low,
            self.high,
            cfg.obstacle_radius,
            cfg.safety_radius,
            cfg.sensing_radius,
            self.visible,
            targets,
            held_pose,
            held_command,
            obs_targets,
            terms,
            obs,
            *nearby,
            cfg.observation == "v2",
            cfg.reward == "learning",
            self.cell_half,
            cfg.obs_sectors,
            cfg.obs_robots,
            cfg.robot_radius,
            self.spacing,
            self.action_high,
            cfg.tracking_scale,
            cfg.clearance_margin,
            cfg.obs_ranges == "ray",
        )
        if not isinstance(rows, slice):
            observations[rows] = obs
            self.held_pose[rows] = held_pose
            self.held_command[rows] = held_command
        self.held_step[rows] = np.where(self.valid, steps[:, None, None], self.held_step[rows])
        for key, value in self.constants.items():
            infos[key][rows] = value
        for key in _ZERO_INFOS:
            infos[key][rows] = 0
        infos["pose"][rows] = measured
        infos["neighbour_poses"][rows] = held_pose
        for key, value in zip(_NEARBY, nearby, strict=True):
            infos[key][rows] = value
        infos["obstacles"][rows] = cells[:, :, : cfg.max_obstacles]
        infos["obstacle_mask"][rows] = self.obstacle_slots < counts[..., None]
        window = ref_index[:, None] + self.horizon
        infos["reference"][rows] = envs[0]._reference_table[window][:, None]
        infos["reference_velocity"][rows] = envs[0]._reference_velocity_table[window][:, None]
        infos["time"][rows] = np.array([env.time for env in envs])[:, None]
        for t, key in enumerate(self.reward_keys):
            infos[key][rows] = terms[:, :, t]
        infos["collisions"][rows] = new
        infos["collisions_total"][rows] = np.stack([env.collisions_total for env in envs])
        infos["action_clipped"][rows] = was_clipped
        infos["clipped_actions"][rows] = np.stack([env.clipped_total for env in envs])
        for j, env in enumerate(envs):
            env._measured = measured[j]
            env._targets = targets[j]
            env._neighbour_age = ages[j]
        return terms


_NEARBY = ("nearby_index", "nearby_mask", "nearby_poses")
