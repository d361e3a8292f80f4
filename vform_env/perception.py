"""What the agents get of the state just reached: measurements, messages, sensed obstacles,
observations, reward terms and infos.

The half of :class:`vform_env.env.VFormationEnv` that senses; split off so that ``env.py``
holds the API and the episode's bookkeeping. :class:`Perception` is a mixin of that class
only: it reads the env's state (true poses, commands, lineup, channel, sensors, world) and
writes what the docstring of :mod:`vform_env.env` documents.
"""

from __future__ import annotations

import numpy as np

from vform_env.infos import fill_nearby, sense_moving
from vform_env.observation import fill_observations, fill_observations_v2, targets_from_parents
from vform_env.rewards import learning_terms, stage_terms
from vform_model.rules import formation_at_goal

__all__ = ["Perception"]

_MOVING_KEYS = ("moving_position", "moving_velocity", "moving_radius", "moving_mask")


class Perception:
    """Sensing for :class:`vform_env.env.VFormationEnv` (see the module docstring)."""

    def _observe(
        self, new_collisions: np.ndarray, was_clipped: np.ndarray
    ) -> tuple[dict, dict, np.ndarray]:
        """Senses the state just reached (by a reset or a step) into fresh arrays, handed out
        as the parallel API's dicts; returns them and the reward terms."""
        out = self._info_builder.allocate_step()
        terms = self._sense(new_collisions, was_clipped, out, self._obs_buffer)
        observations = dict(zip(self.possible_agents, self._obs_buffer.copy(), strict=True))
        return observations, self._info_dicts(out), terms

    def _info_dicts(self, out: dict[str, np.ndarray]) -> dict[str, dict]:
        """The parallel API's infos of the state just sensed, from its per-step arrays."""
        return self._info_builder.dicts(
            self.possible_agents, out, *self._reference_rows(), self.time
        )

    def _reference_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The leader's reference and its velocity from now on, ``(H + 1, 3)`` read-only
        views of the tables."""
        h = self.config.reference_horizon
        k = min(self._start_row + self.steps, len(self._reference_table) - h - 1)
        return self._reference_table[k : k + h + 1], self._reference_velocity_table[k : k + h + 1]

    def _sense(
        self,
        new_collisions: np.ndarray,
        was_clipped: np.ndarray,
        out: dict[str, np.ndarray],
        observations: np.ndarray,
    ) -> np.ndarray:
        """Senses the state just reached: the targets, then from them the observations
        (into ``observations``, ``(N, obs_dim)``), the reward terms (returned) and every key
        of the infos that ``out`` has (into its ``(N, ...)`` arrays: every key's, or the
        per-step keys' of :meth:`InfoBuilder.allocate_step`)."""
        cfg, lineup = self.config, self.lineup
        last = None if self.steps == 0 else self._measured
        measured = self._measured = self._sensors.measure(self._true_poses, last, self._rng)
        reference, reference_velocity = self._reference_rows()
        # A failed robot's target is where it is: no error, no pull.
        self._targets = self._true_poses.copy()
        targets_from_parents(
            self._true_poses[lineup.parent],
            lineup.parent,
            lineup.relative,
            lineup.leader,
            reference[0],
            self._targets,
        )
        if self.steps == 0:
            received = self._channel.reset(self.topology.slot_owner, measured, self._channel_rng)
        else:
            received = self._channel.step(self.steps, measured, self._commands, self._channel_rng)
        self._neighbour_age = received[2]
        out["pose"][:] = measured
        out["neighbour_poses"][:] = received[0]
        out["neighbour_age"][:] = received[2]
        fill_nearby(
            measured,
            self.world.visible,
            cfg.sensing_radius,
            out["nearby_index"],
            out["nearby_mask"],
            out["nearby_poses"],
        )
        moving = self._sense_moving(measured, out)
        cells, counts = self._cells_buffer, self._cells_count
        cells[:] = 0.0  # the padding infos hand out after each robot's cells
        self._nearby.query(measured[:, :2], cells, counts)
        out["obstacles"][:] = cells[:, : cfg.max_obstacles]
        self._info_builder.obstacle_mask(counts, out["obstacle_mask"])
        self._fill_observations(
            measured,
            received,
            reference[0],
            reference_velocity[0],
            cells,
            moving,
            out,
            observations,
        )
        terms = self._reward_terms(cells, moving, out["nearby_index"], new_collisions)
        self._info_builder.fill(
            out,
            reference,
            reference_velocity,
            self.time,
            self._sensors.age,
            terms,
            new_collisions,
            self.collisions_total,
            was_clipped,
            self.clipped_total,
        )
        return terms

    def _fill_observations(
        self,
        measured: np.ndarray,
        received: tuple[np.ndarray, np.ndarray, np.ndarray],
        reference_pose: np.ndarray,
        reference_velocity: np.ndarray,
        cells: np.ndarray,
        moving: tuple[np.ndarray, ...],
        infos: dict[str, np.ndarray],
        out: np.ndarray,
    ) -> None:
        """Every agent's observation vector into ``out`` ``(N, obs_dim)``, from what it
        measures and receives (its target from its parent's pose as last received) and
        what ``infos`` holds of its range sensor (``nearby_*``), in the layout in force."""
        cfg, lineup, topology = self.config, self.lineup, self.topology
        poses, commands, _ = received
        # Slot 0 is the parent's wherever there is one (AgentTopology: parent first).
        targets = measured.copy()
        targets_from_parents(
            poses[:, 0], lineup.parent, lineup.relative, lineup.leader, reference_pose, targets
        )
        if cfg.observation == "v2":
            fill_observations_v2(
                measured,
                targets,
                self._commands,
                poses[:, 0],
                commands[:, 0],
                lineup.parent,
                reference_pose,
                reference_velocity,
                topology.slot_owner,
                poses,
                cells,
                self._cells_count,
                self._cell_half,
                cfg.obs_sectors,
                cfg.obs_radius,
                infos["nearby_index"],
                infos["nearby_poses"],
                cfg.obs_robots,
                cfg.sensing_radius,
                *moving,
                cfg.obs_moving,
                received[2],
                cfg.obs_ages,
                topology.role,
                cfg.robot_radius,
                self.formation_spec.spacing,
                self._spaces.action_high,
                self._spaces.observation_low,
                self._spaces.observation_high,
                out,
                cfg.obs_ranges == "ray",
            )
            return
        fill_observations(
            measured,
            targets,
            self._commands,
            poses[:, 0],
            commands[:, 0],
            lineup.parent,
            reference_pose,
            reference_velocity,
            topology.slot_owner,
            poses,
            cells,
            self._cells_count,
            cfg.obs_obstacles,
            cfg.obs_radius,
            *moving,
            cfg.obs_moving,
            received[2],
            cfg.obs_ages,
            topology.role,
            self._spaces.observation_low,
            self._spaces.observation_high,
            out,
        )

    def _reward_terms(
        self,
        cells: np.ndarray,
        moving: tuple[np.ndarray, ...],
        nearby_index: np.ndarray,
        new_collisions: np.ndarray,
    ) -> np.ndarray:
        """``(N, terms)`` the terms of the reward in force, evaluated on the true state.

        The cells, moving obstacles and robots are the ones found around the measured
        position (what the robot knows), but their distances are measured from the true one.
        """
        cfg, topology = self.config, self.topology
        if cfg.reward == "learning":
            learning_terms(
                self._true_poses,
                self._targets,
                cells,
                self._cells_count,
                self._cell_half,
                moving[0],
                moving[2],
                moving[3],
                nearby_index,
                self._commands,
                self._spaces.action_high,
                new_collisions,
                cfg.robot_radius,
                cfg.tracking_scale,
                cfg.clearance_margin,
                self._terms_buffer,
            )
            return self._terms_buffer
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

    def _at_goal(self) -> bool:
        """The termination rule (:func:`vform_model.rules.formation_at_goal`) now, on the
        robots flying (a failed one is out of the V)."""
        cfg, reference, lineup = self.config, self.reference, self.lineup
        if not self.time >= reference.duration:  # the rule's first test, before any indexing
            return False
        members = lineup.members
        return bool(
            formation_at_goal(
                self._true_poses[members],
                self._targets[members],
                self.time,
                lineup.formation.leader,
                reference.poses[-1, :2],
                reference.duration,
                cfg.goal_tolerance,
                cfg.slot_tolerance,
            )
        )

    def _sense_moving(
        self, measured: np.ndarray, out: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, ...]:
        """What each robot senses of the moving obstacles now, into ``out``'s ``moving_*``
        arrays (returned, in :func:`sense_moving`'s order)."""
        arrays = tuple(out[key] for key in _MOVING_KEYS)
        if len(self.moving) and self.config.max_moving:
            positions, velocities = self.moving.state(self.time)
            sense_moving(
                measured,
                positions,
                velocities,
                self.moving.radius,
                self.config.sensing_radius,
                *arrays,
            )
        else:
            for array in arrays:
                array[:] = 0
        return arrays
