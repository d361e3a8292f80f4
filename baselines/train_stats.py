"""What happened in the training envs while a model trained: contacts, episodes, goals.

:class:`TrainingStats` is an SB3 callback. At every step it reads the slots' ``collisions``
(the contacts each robot began: the env's ``infos`` key, which the training adapters pass
on) and the episodes that ended, terminated (the V reached its goal) or truncated (the
training cap); at the end of each rollout it logs to TensorBoard, under ``train_env/``:

* ``contacts`` — contacts begun in the rollout, and ``contacts_total`` since the start;
* ``contacts_per_1k_robot_steps`` — the rollout's, per thousand robot transitions;
* ``episodes`` and ``goal_rate`` — episodes ended in the rollout, and the share of them that
  reached the goal (random starts and the cap end most training episodes before it: the
  rate of an evaluation is ``vform compare``'s).

:meth:`TrainingStats.summary` is what ``train.json`` records under ``training_envs``.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["TrainingStats"]


class TrainingStats(BaseCallback):
    """Counts contacts and episode ends in the training envs (module docstring).

    Args:
        num_agents: Robots per sub-env (slots ``k N .. k N + N - 1`` are sub-env ``k``).
    """

    def __init__(self, num_agents: int) -> None:
        super().__init__()
        self.num_agents = num_agents
        self.contacts_total = 0
        self.transitions = 0
        self.episodes_total = 0
        self.goals_total = 0
        self._rollout = np.zeros(3, dtype=np.int64)  # contacts, episodes, goals
        self._steps = 0

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        dones = np.asarray(self.locals["dones"])
        contacts = sum(int(info.get("collisions", 0)) for info in infos)
        # One slot per sub-env speaks for its episode (all robots of a V end together).
        ends = np.flatnonzero(dones[:: self.num_agents])
        goals = sum(
            1 for k in ends if not infos[k * self.num_agents].get("TimeLimit.truncated", False)
        )
        self._rollout += (contacts, len(ends), goals)
        self._steps += len(dones)
        return True

    def _on_rollout_end(self) -> None:
        contacts, episodes, goals = (int(v) for v in self._rollout)
        self.contacts_total += contacts
        self.transitions += self._steps
        self.episodes_total += episodes
        self.goals_total += goals
        record = self.logger.record
        record("train_env/contacts", contacts)
        record("train_env/contacts_total", self.contacts_total)
        record("train_env/contacts_per_1k_robot_steps", 1000.0 * contacts / max(self._steps, 1))
        record("train_env/episodes", episodes)
        if episodes:
            record("train_env/goal_rate", goals / episodes)
        self._rollout[:] = 0
        self._steps = 0

    def summary(self) -> dict:
        """``{"transitions", "contacts", "episodes", "goals"}`` over the whole training."""
        return {
            "transitions": int(self.transitions),
            "contacts": int(self.contacts_total),
            "episodes": int(self.episodes_total),
            "goals": int(self.goals_total),
        }
