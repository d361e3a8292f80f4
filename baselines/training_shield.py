"""The DMPC's safety shield in the training loop (``vform train ... --shield``).

:class:`TrainingShield` filters the learner's commands before the training envs apply them:
every env of the in-process vector env gets its own :class:`controllers.shield.ShieldedPolicy`
(one per task env of a cycling slot, each at its env's length scale), whose inner policy is
the learner's command of that step. The learner keeps its own action and its probability
(what PPO's ratio needs); the shield is part of the world it learns in, as in a predictive
safety filter in the loop (Dawood et al. 2023). Every shield is reset with its env's
episode, so its plans and messages are the episode's own.

The shield reads what any policy reads: the env's infos of the state the command acts on.
It costs what the shield costs behind any policy (about 2 ms per env-step of five robots on
one core), far more than the env: shielded training runs at a few thousand robot
transitions a second. :meth:`TrainingShield.summary` says how many commands it changed
(``train.json``'s ``shield``).
"""

from __future__ import annotations

import numpy as np

from controllers.config import DMPCConfig
from controllers.shield import ShieldedPolicy
from vform_env.vector import VectorVFormationEnv

__all__ = ["TrainingShield"]


class _Given:
    """The inner policy of a training shield: the learner's commands of this step."""

    def __init__(self) -> None:
        self.commands: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        self.commands = {}

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        return self.commands


def _config_for(env) -> DMPCConfig:
    """The DMPC's default config at the env's length scale (what ``+shield`` runs under)."""
    scale = float(env.length_scale)
    return DMPCConfig() if scale == 1.0 else DMPCConfig.from_dict({"length_scale": scale})


class TrainingShield:
    """Shields every env of a vector env (module docstring)."""

    def __init__(self) -> None:
        self._shields: dict[int, tuple[ShieldedPolicy, _Given]] = {}
        self.commands = 0
        self.changed = 0

    def _shield(self, env) -> tuple[ShieldedPolicy, _Given]:
        found = self._shields.get(id(env))
        if found is None:
            inner = _Given()
            found = (ShieldedPolicy.from_env(env, inner, _config_for(env)), inner)
            self._shields[id(env)] = found
        return found

    def __call__(
        self,
        vector: VectorVFormationEnv,
        commands: np.ndarray,
        observations: np.ndarray,
        infos: dict[str, np.ndarray],
        fresh: np.ndarray,
    ) -> np.ndarray:
        """``commands`` ``(B, N, 3)`` (in the envs' units) as every env's shield passes
        them, given the state they act on (``observations``, ``infos``: the vector env's
        arrays); ``fresh[k]``: env ``k``'s episode has just begun (its shield is reset)."""
        out = np.array(commands, dtype=np.float64)
        keys = list(infos)
        for k, env in enumerate(vector.envs):
            shield, inner = self._shield(env)
            if fresh[k]:
                shield.reset()
            agents = env.agents or env.possible_agents
            index = env.agent_name_mapping
            rows = [index[a] for a in agents]
            inner.commands = {a: out[k, i] for a, i in zip(agents, rows, strict=True)}
            agent_infos = {
                a: {key: infos[key][k, i] for key in keys}
                for a, i in zip(agents, rows, strict=True)
            }
            agent_obs = {a: observations[k, i] for a, i in zip(agents, rows, strict=True)}
            filtered = shield.act(agent_obs, agent_infos)
            report = shield.last_report
            self.commands += int(report.changed.size)
            self.changed += int(report.changed.sum())
            for a, i in zip(agents, rows, strict=True):
                out[k, i] = filtered[a]
        return out

    def summary(self) -> dict[str, float | int]:
        """``{"commands", "changed", "changed_fraction"}`` since the training began."""
        fraction = self.changed / self.commands if self.commands else 0.0
        return {"commands": self.commands, "changed": self.changed, "changed_fraction": fraction}
