"""Classical baselines: a leader-follower feedback controller with potential-field obstacle
repulsion, and a random policy. Both read only ``infos`` (or the action space), like the DMPC.

They read the env's info layout (:mod:`vform_env.env`): ``parent`` is an index (``-1`` for
the leader), neighbour slot 0 is the parent, obstacle cells come padded with a mask. Both are
:class:`vform_model.policy.Policy` objects, driven by ``reset()`` and
``act(observations, infos) -> actions``; the evaluation names them ``pf`` and ``random``
(:mod:`vform_eval.policies`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vform_model.geometry import offset_point, world_to_body, wrap_to_pi

__all__ = ["PotentialFieldConfig", "PotentialFieldPolicy", "RandomPolicy"]


class RandomPolicy:
    """Uniformly random actions from each agent's action space (seeded).

    Args:
        env: The env (its action spaces are used).
        seed: Seed of the action sampling; ``reset()`` restarts the same sequence.
    """

    def __init__(self, env, seed: int = 0) -> None:
        base = getattr(env, "unwrapped", env)
        self.agents = list(base.possible_agents)
        self.low = base.action_space(self.agents[0]).low.astype(float)
        self.high = base.action_space(self.agents[0]).high.astype(float)
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        return {
            agent: self._rng.uniform(self.low, self.high).astype(np.float32)
            for agent in self.agents
            if agent in infos
        }


@dataclass(frozen=True)
class PotentialFieldConfig:
    """Gains of :class:`PotentialFieldPolicy`.

    Attributes:
        position_gain: Proportional gain on the position error [1/s].
        heading_gain: Proportional gain on the heading error [1/s].
        repulsion_gain: Strength of the obstacle repulsion [map units^3/s].
        influence_radius: Obstacle cells farther than this do not repel [map units].
        feedforward: Whether the leader adds its reference velocity (followers have none:
            infos carry their parent's pose, not its velocity).
    """

    position_gain: float = 1.5
    heading_gain: float = 2.0
    repulsion_gain: float = 0.6
    influence_radius: float = 3.0
    feedforward: bool = True

    def __post_init__(self) -> None:
        for name in ("position_gain", "heading_gain", "repulsion_gain", "influence_radius"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")


class PotentialFieldPolicy:
    """Leader-follower feedback: P control on the formation error plus obstacle repulsion.

    The leader tracks its reference, each follower the slot its virtual leader's measured
    pose defines; obstacle cells within ``influence_radius`` push with the classic
    ``k (1/d - 1/r0) / d^2`` field. Commands are clipped to the action box.
    """

    def __init__(self, env, config: PotentialFieldConfig | None = None) -> None:
        base = getattr(env, "unwrapped", env)
        self.agents = list(base.possible_agents)
        self.config = config or PotentialFieldConfig()
        self.high = base.action_space(self.agents[0]).high.astype(float)
        self.index = {a: i for i, a in enumerate(self.agents)}

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        cfg = self.config
        poses = {agent: np.asarray(info["pose"], dtype=float) for agent, info in infos.items()}
        actions = {}
        for agent, info in infos.items():
            pose = poses[agent]
            if info["parent"] < 0:  # the leader
                target = np.asarray(info["reference"][0], dtype=float)
                velocity = np.asarray(info["reference_velocity"][0], dtype=float)
                world_velocity = np.array(
                    [np.cos(target[2]) * velocity[0], np.sin(target[2]) * velocity[0]]
                )
                target_rate = velocity[2]
            else:
                parent = np.asarray(info["neighbour_poses"][0], dtype=float)  # parent first
                ox, oy = info["offset"]
                target = np.array([*offset_point(*parent, ox, oy), parent[2]])
                world_velocity, target_rate = np.zeros(2), 0.0
            push = np.zeros(2)
            cells = np.asarray(info["obstacles"], dtype=float).reshape(-1, 2)
            cells = cells[np.asarray(info["obstacle_mask"], dtype=bool)]
            if len(cells):
                gap = pose[:2] - cells
                d = np.maximum(np.hypot(gap[:, 0], gap[:, 1]), 1e-6)
                near = d < cfg.influence_radius
                weight = (
                    cfg.repulsion_gain * (1 / d[near] - 1 / cfg.influence_radius) / d[near] ** 2
                )
                push = (weight[:, None] * gap[near] / d[near, None]).sum(axis=0)
            world = cfg.position_gain * (target[:2] - pose[:2]) + push
            rate = cfg.heading_gain * wrap_to_pi(target[2] - pose[2])
            if cfg.feedforward:
                world = world + world_velocity
                rate = rate + target_rate
            command = np.array([*world_to_body(world, pose[2]), rate])
            actions[agent] = np.clip(command, -self.high, self.high).astype(np.float32)
        return actions
