"""Labelled states for imitation (``vform train --algo bc | dagger``): the DMPC labels every
state its envs visit, whoever drives.

:class:`Collector` holds one env per training task (:class:`baselines.training_envs.
EnvFactory`, the envs ``vform train`` builds, so the observations are those PPO learns
from) and the DMPC of each (:meth:`controllers.policy.DMPCPolicy.from_env`, the paper's
controller at the env's length scale, as ``vform run --policy dmpc`` builds it). It runs
whole episodes, cycling through the tasks, until a budget of labelled transitions (one
robot for one control step) is reached. At every step the DMPC's ``act`` is called on the
env's infos — also where its commands are not the ones applied, so that its plans and
message bus stay those of a controller running on these robots — and its command for each
robot is that robot's label. The command applied is the DMPC's with probability ``beta``,
else the learner's (drawn per robot and step): ``beta = 1`` is behaviour cloning's data,
``beta = 0`` DAgger's learner driving alone. Where the DMPC drives, ``noise`` > 0 perturbs
the command it applies (not its label) with Gaussian noise, DART-style (Laskey et al.,
2017): the data then hold the DMPC's corrections from states near its route that a
slightly wrong student reaches, at no cost of a learner in the loop. :class:`Dataset`
aggregates the batches.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces
from tqdm import tqdm

from baselines.training_envs import EnvFactory
from controllers.policy import DMPCPolicy
from vform_env.suites import SuiteEntry

__all__ = ["Batch", "Collector", "Dataset", "Learner"]

Learner = Callable[[np.ndarray], np.ndarray]
"""Actions ``(n, A)`` for observations ``(n, D)`` (a deterministic ``model.predict``)."""


@dataclass
class Batch:
    """The labelled transitions of one :meth:`Collector.collect`, in the order visited.

    Attributes:
        observations: ``(n, D)`` float32, each robot's observation.
        labels: ``(n, A)`` float32, the DMPC's command for that robot there [map units / s,
            rad / s].
        actions: ``(n, A)`` float32, the command applied (the DMPC's or the learner's).
        driven: ``(n,)`` bool, whether the learner's command was applied.
        episode: ``(n,)`` int, the collector's running episode number of each row.
        episodes: Episodes started.
        goals: Episodes that ended at the goal.
        collisions: New contacts over all robots and steps.
        steps: Env steps taken.
    """

    observations: np.ndarray
    labels: np.ndarray
    actions: np.ndarray
    driven: np.ndarray
    episode: np.ndarray
    episodes: int = 0
    goals: int = 0
    collisions: int = 0
    steps: int = 0

    def __len__(self) -> int:
        return len(self.labels)

    def stats(self) -> dict:
        """The counts, for ``train.json``."""
        return {
            "transitions": len(self),
            "learner_share": float(self.driven.mean()) if len(self) else 0.0,
            "episodes": self.episodes,
            "goals": self.goals,
            "collisions": self.collisions,
            "steps": self.steps,
        }


@dataclass
class Dataset:
    """Every labelled state so far (DAgger's aggregate); ``round`` says which round each
    row was collected in."""

    observations: list[np.ndarray] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    rounds: list[np.ndarray] = field(default_factory=list)

    def add(self, batch: Batch, round_index: int) -> None:
        self.observations.append(batch.observations)
        self.labels.append(batch.labels)
        self.rounds.append(np.full(len(batch), round_index, dtype=np.int64))

    def __len__(self) -> int:
        return sum(len(labels) for labels in self.labels)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(observations, labels)`` of every row, concatenated."""
        return np.concatenate(self.observations), np.concatenate(self.labels)


def _union_box(boxes: Sequence[spaces.Box]) -> spaces.Box:
    """The smallest box holding every task's action box (a suite may mix length scales)."""
    low = np.min([box.low for box in boxes], axis=0)
    high = np.max([box.high for box in boxes], axis=0)
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


class Collector:
    """The training tasks' envs, each with its DMPC teacher, and the running episode count.

    Args:
        tasks: The training scenarios (:func:`baselines.training_envs.resolve_tasks`).
        overrides: :class:`vform_env.EnvConfig` overrides for every task.
        max_steps: Episode cap in control steps (``None``: each task's whole length).
        seed: Episode ``e`` (counted over every :meth:`collect`) runs task
            ``e % len(tasks)`` reset with seed ``seed + e``.

    Raises:
        ValueError: The tasks' observation shapes differ, or the DMPC does not fit a
            task's env (:meth:`~controllers.policy.DMPCPolicy.from_env`).
    """

    def __init__(
        self,
        tasks: Sequence[SuiteEntry],
        overrides: dict | None = None,
        max_steps: int | None = None,
        seed: int = 0,
    ) -> None:
        self.tasks = tuple(tasks)
        self.envs = [EnvFactory((task,), dict(overrides or {}), max_steps)() for task in tasks]
        self.teachers = [DMPCPolicy.from_env(env) for env in self.envs]
        first = self.envs[0].possible_agents[0]
        self.observation_space = self.envs[0].observation_space(first)
        for task, env in zip(self.tasks, self.envs, strict=True):
            shape = env.observation_space(env.possible_agents[0]).shape
            if shape != self.observation_space.shape:
                raise ValueError(
                    f"task {task.name or task.scenario} (seed {task.seed}) observes {shape}, "
                    f"the first task {self.observation_space.shape}: one shared policy needs "
                    "one observation layout"
                )
        self.action_space = _union_box(
            [env.action_space(env.possible_agents[0]) for env in self.envs]
        )
        self.seed = int(seed)
        self.episode = 0

    @property
    def teacher_config(self) -> dict:
        """The first task's DMPC settings (the others differ at most in length scale)."""
        return self.teachers[0].team.config.to_dict()

    def collect(
        self,
        transitions: int,
        learner: Learner | None = None,
        beta: float = 1.0,
        rng: np.random.Generator | None = None,
        progress: bool = False,
        description: str = "collecting",
        noise: float = 0.0,
    ) -> Batch:
        """Labelled transitions, at least ``transitions`` (whole env steps: at most one
        step's robots more), from episodes that start fresh.

        Args:
            transitions: The budget of robot transitions.
            learner: The policy that drives where the DMPC does not; required when
                ``beta < 1``.
            beta: The probability that a robot's applied command is the DMPC's, per robot
                and step.
            rng: The draws of the mixture (default: seeded with the collector's seed and
                episode count).
            progress: Show a progress bar over the transitions.
            description: Its label.
            noise: Standard deviation of the Gaussian noise added, independently per robot,
                step and entry, to the commands the DMPC applies (its labels stay clean),
                as a fraction of the action box's half-width; the result is clipped to
                the box.
        """
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta!r}")
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise must be in [0, 1], got {noise!r}")
        if beta < 1.0 and learner is None:
            raise ValueError("a learner is needed to drive where the DMPC does not (beta < 1)")
        if rng is None:
            rng = np.random.default_rng([self.seed, self.episode])
        rows: dict[str, list] = {"obs": [], "labels": [], "actions": [], "driven": [], "ep": []}
        batch = Batch(*(np.empty(0) for _ in range(5)))
        count = 0
        bar = tqdm(total=transitions, unit="step", desc=description, disable=not progress)
        try:
            while count < transitions:
                labelled = self._episode(
                    transitions - count, learner, beta, rng, rows, batch, bar, noise
                )
                if labelled == 0:
                    raise RuntimeError(f"episode {self.episode - 1} ended before its first step")
                count += labelled
        finally:
            bar.close()
        width = self.action_space.shape[0]
        batch.observations = np.concatenate(rows["obs"]).astype(np.float32, copy=False)
        batch.labels = np.concatenate(rows["labels"]).reshape(-1, width)
        batch.actions = np.concatenate(rows["actions"]).reshape(-1, width)
        batch.driven = np.concatenate(rows["driven"]).astype(bool)
        batch.episode = np.concatenate(rows["ep"]).astype(np.int64)
        return batch

    def _episode(self, budget, learner, beta, rng, rows, batch: Batch, bar, noise=0.0) -> int:
        """Runs one episode, until it ends or ``budget`` transitions are labelled; returns
        how many were."""
        k = self.episode % len(self.envs)
        env, teacher = self.envs[k], self.teachers[k]
        observations, infos = env.reset(seed=self.seed + self.episode)
        teacher.reset()
        episode, self.episode = self.episode, self.episode + 1
        batch.episodes += 1
        count = 0
        while env.agents and count < budget:
            agents = list(env.agents)
            observations = {a: observations[a] for a in agents}
            infos = {a: infos[a] for a in agents}
            commands = teacher.act(observations, infos)
            matrix = np.stack([np.asarray(observations[a], dtype=np.float32) for a in agents])
            labels = np.stack([np.asarray(commands[a], dtype=np.float32) for a in agents])
            driven = np.zeros(len(agents), dtype=bool)
            if beta < 1.0:
                driven = rng.random(len(agents)) >= beta
            applied = labels.copy()
            if noise > 0.0:
                low, high = self.action_space.low, self.action_space.high
                jitter = rng.normal(0.0, noise, labels.shape) * (high - low) / 2
                expert = ~driven
                applied[expert] = np.clip(labels[expert] + jitter[expert], low, high)
            if driven.any():
                applied[driven] = np.asarray(learner(matrix[driven]), dtype=np.float32)
            observations, _, terminations, _, infos = env.step(
                dict(zip(agents, applied, strict=True))
            )
            for key, value in zip(
                ("obs", "labels", "actions", "driven", "ep"),
                (matrix, labels, applied, driven, np.full(len(agents), episode)),
                strict=True,
            ):
                rows[key].append(value)
            batch.steps += 1
            batch.collisions += sum(int(infos[a]["collisions"]) for a in agents if a in infos)
            count += len(agents)
            bar.update(min(len(agents), bar.total - bar.n))
            if terminations and all(terminations.values()):  # the V is at the goal
                batch.goals += 1
        return count
