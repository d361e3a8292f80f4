"""A single-agent gymnasium view: one learner drives one follower, the DMPC drives the rest.

``gymnasium.make("vform/Follower-v0", scenario="corridor")`` (registered when
:mod:`baselines` is imported) or :class:`FollowerEnv` directly. The learner's observation,
action and reward are those of its robot in the parallel env (:mod:`vform_env.env`);
its teammates are driven by :class:`controllers.policy.DMPCPolicy`, which still plans for
the learner's robot from its measured pose but whose command for it is replaced by the
learner's. Termination and truncation are the parallel env's (all robots end together);
the info dict is its robot's, in the parallel env's fixed layout (numbers only, fixed shapes:
what ``gymnasium.vector`` stacks).

The default learner is the first second-layer follower (``robot_0`` of 5): a leaf of the
topology, so no teammate tracks it and a poor learner cannot drag the V apart.
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import gymnasium
import numpy as np

import vform_env
from baselines import FOLLOWER_ENV_ID
from controllers.config import DMPCConfig
from controllers.policy import DMPCPolicy
from vform_env.scenario import Scenario

__all__ = ["FOLLOWER_ENV_ID", "FollowerEnv"]


class FollowerEnv(gymnasium.Env):
    """One follower of a DMPC-driven V as a gymnasium env.

    Args:
        scenario: A registry name or a :class:`vform_env.Scenario`.
        follower: The learner's agent name; ``None``: the first robot of layer 2 (of the
            deepest layer when the V has fewer).
        max_steps: Episode cap in control steps (``None``: the scenario's whole length).
        dmpc: Settings of the teammates' DMPC.
        render_mode: ``None`` or ``"rgb_array"``.
        **overrides: Other :class:`vform_env.EnvConfig` overrides.

    Raises:
        ValueError: The follower is unknown or is the leader; bad overrides.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str | Scenario = "open",
        follower: str | None = None,
        max_steps: int | None = 500,
        dmpc: DMPCConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.parallel = vform_env.parallel_env(
            scenario, render_mode=render_mode, max_steps=max_steps, **overrides
        )
        formation = self.parallel.formation
        agents = self.parallel.possible_agents
        if follower is None:
            layers = formation.layer
            depth = min(2, int(layers.max()))
            follower = agents[int(np.flatnonzero(layers == depth)[0])]
        if follower not in agents:
            raise ValueError(f"unknown follower {follower!r}; agents: {agents}")
        if agents.index(follower) == formation.leader:
            raise ValueError(f"{follower} is the leader; choose a follower")
        self.follower = follower
        self.observation_space = self.parallel.observation_space(follower)
        self.action_space = self.parallel.action_space(follower)
        self.team = DMPCPolicy.from_env(self.parallel, dmpc)
        self._observations: dict = {}
        self._infos: dict = {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._observations, self._infos = self.parallel.reset(seed=seed, options=options)
        self.team.reset()
        return self._observations[self.follower], copy.deepcopy(self._infos[self.follower])

    def step(self, action):
        if not self.parallel.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        actions = self.team.act(self._observations, self._infos)
        actions[self.follower] = np.asarray(action, dtype=np.float32)
        observations, rewards, terminations, truncations, infos = self.parallel.step(actions)
        self._observations, self._infos = observations, infos
        agent = self.follower
        return (
            observations[agent],
            float(rewards[agent]),
            bool(terminations[agent]),
            bool(truncations[agent]),
            # The DMPC teammates read these infos at the next step: the learner gets its own
            # copy, which it may keep or modify without steering them.
            copy.deepcopy(infos[agent]),
        )

    def render(self):
        return self.parallel.render()

    def close(self) -> None:
        self.parallel.close()
