"""The training envs of ``vform train``: scenarios or a suite as the agent-slot ``VecEnv``.

:func:`resolve_tasks` turns a scenario or suite name into frozen suite entries (or takes
entries whose scenario is built already: a user's map, ``vform train --map``);
:class:`EnvFactory` builds one sub-env over them (picklable, for worker processes), a
:class:`TaskCycle` when there are several, each sub-env starting at its own entry;
:func:`make_training_env` puts ``n_envs`` of them behind an SB3 adapter — in-process, one
:class:`vform_env.VectorVFormationEnv` (:func:`training_vector_env`,
:mod:`baselines.sb3_vector`); with worker processes, :mod:`baselines.sb3`'s —
monitored, with rewards scaled where the reward is the paper's (the learning reward's terms
are bounded already) and with actions in each env's own box or normalised;
:func:`training_options` resolves the env options the training records in ``train.json``
(what :func:`baselines.provenance.load_trained` checks an evaluation env against).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

import vform_env
from baselines.provenance import env_options
from baselines.sb3 import make_vec_env
from baselines.sb3_vector import VectorAgentVecEnv
from vform_env import scenarios, suites
from vform_env.suites import SuiteEntry
from vform_env.vector import VectorVFormationEnv, copy_env

__all__ = [
    "DEFAULT_MAX_STEPS",
    "DEFAULT_RANDOM_START",
    "EnvFactory",
    "TaskCycle",
    "make_training_env",
    "resolve_tasks",
    "training_options",
    "training_vector_env",
]

# 50 s: a whole scenario runs 1900-3100 steps, shorter episodes give more starts per budget
# (and, with random starts, starts all along each path).
DEFAULT_MAX_STEPS = 500
# The share of training episodes that start at a random point of their path (the env option
# random_start): with 50 s episodes, the rest of a 230 s path is otherwise never seen.
DEFAULT_RANDOM_START = 0.8


class TaskCycle(ParallelEnv):
    """Several parallel envs with the same agents and spaces, one episode each in turn.

    ``reset(seed=s)`` starts the next env's episode with seed ``s`` and seeds a stream from
    which every later ``reset(seed=None)`` draws its env's seed, so a seeded cycle replays.

    Args:
        envs: The envs to cycle over.
        start: Index of the first env.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "vform_task_cycle",
        "render_modes": [],
        "is_parallelizable": True,
    }

    def __init__(self, envs: Sequence[ParallelEnv], start: int = 0) -> None:
        if not envs:
            raise ValueError("TaskCycle needs at least one env")
        first = envs[0]
        for env in envs[1:]:
            if list(env.possible_agents) != list(first.possible_agents):
                raise ValueError("every env of a TaskCycle must have the same agents")
        self.envs = list(envs)
        self.possible_agents = list(first.possible_agents)
        self.render_mode = None
        self._next = start % len(self.envs)
        self.current = self.envs[self._next]
        self._seeds: np.random.Generator | None = None

    @property
    def agents(self) -> list[str]:
        return self.current.agents

    def observation_space(self, agent: str):
        return self.current.observation_space(agent)

    def action_space(self, agent: str):
        return self.current.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.current = self.envs[self._next]
        self._next = (self._next + 1) % len(self.envs)
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        elif self._seeds is not None:
            seed = int(self._seeds.integers(2**31 - 1))
        return self.current.reset(seed=seed, options=options)

    def step(self, actions: dict):
        return self.current.step(actions)

    def close(self) -> None:
        for env in self.envs:
            env.close()


@dataclass(frozen=True)
class EnvFactory:
    """Builds one training sub-env (picklable, so it can be built in a worker process).

    Attributes:
        tasks: The scenarios, as suite entries (the hash is checked at build time).
        overrides: :class:`vform_env.EnvConfig` overrides for every task.
        max_steps: Episode cap (``None``: each task's own length).
        start: Index of the sub-env's first task.
    """

    tasks: tuple[SuiteEntry, ...]
    overrides: dict = field(default_factory=dict)
    max_steps: int | None = DEFAULT_MAX_STEPS
    start: int = 0

    def __call__(self) -> ParallelEnv:
        envs = []
        for task in self.tasks:
            caps = [m for m in (task.max_steps, self.max_steps) if m is not None]
            overrides = {**self.overrides, "max_steps": min(caps) if caps else None}
            options = suites.entry_options(task, overrides)  # the entry's own, e.g. its channel
            envs.append(vform_env.parallel_env(_scenario(task), **options))
        return envs[0] if len(envs) == 1 else TaskCycle(envs, self.start)


def _scenario(task) -> vform_env.Scenario:
    """A task's scenario: the one it carries built (a map entry's ``built``), or its registry
    build, checked against the entry's frozen hash."""
    built = getattr(task, "built", None)
    return built if built is not None else suites.build(task)


def resolve_tasks(
    scenario_or_suite: str | Sequence | Callable[[], Sequence], seed: int
) -> tuple[str, str, tuple[SuiteEntry, ...]]:
    """``("scenario" | "suite" | "map", name, entries)`` for a scenario name, a suite name or
    ``suite:NAME``, or entries with their scenario built (``built``: one per seed of a user's
    map, :class:`vform_eval.map_task.MapEntry`), which train as they are, or a function
    returning those (called here, after a training's checks: planning a map is work). A
    single scenario is built with ``seed`` (like ``vform run``)."""
    if callable(scenario_or_suite):
        scenario_or_suite = scenario_or_suite()
    if not isinstance(scenario_or_suite, str):
        entries = tuple(scenario_or_suite)
        if not entries or any(getattr(entry, "built", None) is None for entry in entries):
            raise ValueError("expected a scenario, a suite, or entries with a built scenario")
        return "map", entries[0].scenario, entries
    kind, _, rest = scenario_or_suite.partition(":")
    if rest and kind == "suite":
        return "suite", rest, tuple(suites.suite(rest))
    if rest and kind == "scenario":
        scenario_or_suite = rest
    elif rest:
        raise ValueError(f"expected a scenario, a suite or suite:NAME, got {scenario_or_suite!r}")
    if scenario_or_suite in scenarios.names():
        scenario = scenarios.get_scenario(scenario_or_suite, seed)
        entry = SuiteEntry(scenario_or_suite, seed, scenario.content_hash(), None)
        return "scenario", scenario_or_suite, (entry,)
    if scenario_or_suite in suites.suite_names():
        return "suite", scenario_or_suite, tuple(suites.suite(scenario_or_suite))
    raise ValueError(
        f"unknown scenario or suite {scenario_or_suite!r}; scenarios: "
        f"{', '.join(scenarios.names())}; suites: {', '.join(suites.suite_names())}"
    )


def make_training_env(
    tasks: Sequence[SuiteEntry],
    n_envs: int,
    overrides: dict | None = None,
    max_steps: int | None = DEFAULT_MAX_STEPS,
    processes: bool | None = None,
    gamma: float = 0.99,
    scale_rewards: bool = True,
    normalise_actions: bool = False,
    action_filter=None,
):
    """The agent-slot ``VecEnv`` of ``n_envs`` sub-envs over ``tasks``, monitored (episode
    returns in the raw reward), with rewards scaled by their running return deviation when
    ``scale_rewards`` (a ``VecNormalize`` of rewards only: the paper reward spans five orders
    of magnitude), and SB3's actions normalised to each env's box when
    ``normalise_actions`` (:data:`baselines.sb3.ACTION_CONVENTIONS`).

    Observations are never normalised here, so a trained model needs no saved statistics to
    act: ``SB3Policy`` feeds it the env's observations (v2's are normalised by the env).
    ``action_filter`` (the training shield) needs the in-process vector env.
    """
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if processes is None:  # make_vec_env's rule: workers only with a spare core each
        processes = n_envs > 1 and (os.cpu_count() or 1) > n_envs
    if processes and action_filter is not None:
        raise ValueError("the training shield filters the in-process vector env: use --vec inproc")
    if processes:
        fns = [
            EnvFactory(tuple(tasks), dict(overrides or {}), max_steps, start=k)
            for k in range(n_envs)
        ]
        slots = make_vec_env(fns, processes=True, normalise_actions=normalise_actions)
    else:
        vector = training_vector_env(tasks, n_envs, overrides, max_steps)
        # Only the contacts, for the training's statistics (baselines.train_stats): a dict
        # per slot and step costs, and SB3 reads none of the rest.
        slots = VectorAgentVecEnv(
            vector,
            ("collisions",),
            normalise_actions=normalise_actions,
            action_filter=action_filter,
        )
    monitored = VecMonitor(slots)
    if not scale_rewards:
        return monitored
    return VecNormalize(monitored, norm_obs=False, norm_reward=True, gamma=gamma)


def training_vector_env(
    tasks: Sequence[SuiteEntry],
    n_envs: int,
    overrides: dict | None = None,
    max_steps: int | None = DEFAULT_MAX_STEPS,
) -> VectorVFormationEnv:
    """The in-process training env: ``n_envs`` envs of one vector env (``SAME_STEP``
    autoreset), env ``k`` cycling over ``tasks`` from entry ``k`` on, exactly as
    ``EnvFactory(tasks, ..., start=k)`` does. Each task's scenario is built (planned) once
    and copied for every env."""
    # Entries of one scenario under the same options (a suite's seeds of a fixed map) share
    # one built env: their copies are then sensed in one batch (vform_env.batched).
    cache: dict[tuple, ParallelEnv] = {}
    built = []
    for task in tasks:
        key = (getattr(task, "content_hash", None), task.max_steps, task.options)
        if key[0] is None or key not in cache:
            cache[key] = EnvFactory((task,), dict(overrides or {}), max_steps)()
        built.append(cache[key])
    t = len(built)
    slots = [[copy_env(built[(k + e) % t]) for e in range(t)] for k in range(n_envs)]
    return VectorVFormationEnv.cycling(slots, autoreset_mode=AutoresetMode.SAME_STEP)


def training_options(
    tasks: Sequence[SuiteEntry], overrides: dict, max_steps: int | None
) -> dict[str, Any]:
    """The resolved env options of the training tasks (:func:`~baselines.provenance.
    env_options`), a list of the values where tasks differ. Building each task's env here
    also fails on a scenario the overrides cannot be flown on before any worker starts."""
    per_task = []
    for task in tasks:
        env = EnvFactory((task,), overrides, max_steps)()
        per_task.append(env_options(env))
        env.close()
    robots = sorted({options["num_robots"] for options in per_task})
    if len(robots) > 1:
        raise ValueError(
            f"the training scenarios fly V's of {robots} robots: one shared policy needs the "
            "same number in every one (set num_robots)"
        )
    merged = {}
    for name in per_task[0]:
        values = []
        for options in per_task:
            if options[name] not in values:
                values.append(options[name])
        merged[name] = values[0] if len(values) == 1 else values
    return merged
