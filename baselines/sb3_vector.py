"""stable-baselines3 on the array-native vector env: one shared policy drives every robot.

:class:`VectorAgentVecEnv` is :class:`baselines.sb3.AgentVecEnv` over a
:class:`vform_env.VectorVFormationEnv` instead of ``K`` parallel envs: the same ``K * N``
slots (slot ``k * N + j`` is robot ``j`` of env ``k``), the same seeding (``seed(s)`` gives
env ``k`` the seed ``s + k``; auto-resets pass ``None``), the same ``terminal_observation``
and ``TimeLimit.truncated`` infos and the same per-slot info keys, so the two adapters give
SB3 identical observations, rewards and dones for the same actions
(``tests/baselines/test_sb3_vector.py``). What differs is the cost: observations, rewards and
infos come as stacked arrays from one call, with no per-agent dicts on the way
(``benchmarks/rl_throughput.py``). ``vform train`` uses it whenever it steps in-process.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

from baselines.sb3 import DEFAULT_INFO_KEYS, AgentSlots, unit_box
from vform_env.vector import VectorVFormationEnv

__all__ = ["VectorAgentVecEnv"]


class VectorAgentVecEnv(AgentSlots, VecEnv):
    """A :class:`~vform_env.VectorVFormationEnv` (``SAME_STEP`` autoreset) as an SB3
    ``VecEnv`` with a slot per robot.

    Args:
        vector: The vector env; its autoreset mode must be ``SAME_STEP`` (SB3 resets an
            ended env within the step and reads the last observation from the infos).
        info_keys: Env info entries copied into each slot's info dict.
        normalise_actions: SB3 acts in ``[-1, 1]^3``, each env's fraction of its own
            action box (:data:`baselines.sb3.ACTION_CONVENTIONS`), instead of in its units.
        action_filter: Called as ``filter(vector, commands, observations, infos, fresh)``
            before every step with the commands in the envs' units ``(B, N, 3)``, the state
            they act on (the last observations and infos) and ``fresh`` ``(B,)``, whether
            each env's episode has just begun; returns the commands to apply (the training
            shield, :class:`baselines.training_shield.TrainingShield`). SB3 keeps its own
            actions.

    Raises:
        ValueError: Another autoreset mode.
    """

    def __init__(
        self,
        vector: VectorVFormationEnv,
        info_keys: Sequence[str] = DEFAULT_INFO_KEYS,
        normalise_actions: bool = False,
        action_filter=None,
    ) -> None:
        if vector.autoreset_mode is not AutoresetMode.SAME_STEP:
            raise ValueError(
                f"VectorAgentVecEnv needs autoreset_mode SAME_STEP, got {vector.autoreset_mode}"
            )
        self.vector = vector
        self.info_keys = tuple(info_keys)
        self.agents = list(vector.possible_agents)
        self.num_agents = len(self.agents)
        self.num_sub_envs = vector.num_envs
        first = vector.envs[0]
        self._actions: np.ndarray | None = None
        self.normalise_actions = bool(normalise_actions)
        self.action_filter = action_filter
        self._last: tuple | None = None  # (observations, infos) the next actions act on
        self._fresh = np.ones(vector.num_envs, dtype=bool)
        action_space = first.action_space(self.agents[0])
        if self.normalise_actions:
            action_space = unit_box(action_space)
        super().__init__(
            self.num_sub_envs * self.num_agents,
            first.observation_space(self.agents[0]),
            action_space,
        )

    def _slot_infos(self, infos: dict[str, np.ndarray], k: int) -> list[dict]:
        columns = [(key, infos[key][k]) for key in self.info_keys if key in infos]
        return [{key: column[j] for key, column in columns} for j in range(self.num_agents)]

    # -- VecEnv API -------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        a = self.num_agents
        seeds = [self._seeds[k * a] for k in range(self.num_sub_envs)]
        obs, infos = self.vector.reset(seed=seeds)
        self._last, self._fresh[:] = (obs, infos), True
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [
            info for k in range(self.num_sub_envs) for info in self._slot_infos(infos, k)
        ]
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions).reshape(self.num_sub_envs, self.num_agents, -1)
        if self.normalise_actions:  # each env's own box: a cycling slot's task may change it
            agent = self.agents[0]
            bounds = np.stack([env.action_space(agent).high for env in self.vector.envs])
            actions = actions * bounds[:, None, :].astype(np.float64)
        if self.action_filter is not None:
            actions = self.action_filter(self.vector, actions, *self._last, self._fresh)
        self._actions = actions

    def step_wait(self):
        obs, rewards, _, truncations, infos = self.vector.step(self._actions)
        ended = infos["_final_obs"]
        if self.action_filter is not None:
            self._last = (obs, {k: v for k, v in infos.items() if k in self.vector.info_layout})
            self._fresh[:] = ended
        final_obs, final_info = infos["final_obs"], infos["final_info"]
        slot_infos = []
        a = self.num_agents
        for k in range(self.num_sub_envs):
            if not ended[k]:
                slot_infos.extend(self._slot_infos(infos, k))
                continue
            # The ending step's infos, then where SB3 looks for the last observation.
            ending = self._slot_infos(final_info, k)
            # Truncated (time out) only where the V did not reach its goal on that step.
            cut = bool(truncations[k].any())
            for j, info in enumerate(ending):
                info["terminal_observation"] = final_obs[k, j]
                info["TimeLimit.truncated"] = cut
            slot_infos.extend(ending)
            self.reset_infos[k * a : (k + 1) * a] = self._slot_infos(infos, k)
        dones = np.repeat(ended, a)
        return (
            obs.reshape(self.num_envs, -1),
            rewards.reshape(-1).astype(np.float32),
            dones,
            slot_infos,
        )

    def close(self) -> None:
        self.vector.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        envs = self.vector.envs
        return [getattr(envs[i // self.num_agents], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for k in sorted({i // self.num_agents for i in self._get_indices(indices)}):
            setattr(self.vector.envs[k], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        return [
            getattr(self.vector.envs[i // self.num_agents], method_name)(
                *method_args, **method_kwargs
            )
            for i in self._get_indices(indices)
        ]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> list[np.ndarray | None]:
        return [None] * self.num_sub_envs
