"""Roll out any policy on the env and record what happened: the one scoring path for all.

This module owns the policy protocol. A *policy* is anything with ``reset()`` and
``act(observations, infos) -> actions`` (:class:`Policy`): the
:class:`controllers.policy.DMPCPolicy`, the classical controllers of
:mod:`baselines.classic`, SB3 models through :class:`baselines.sb3.SB3Policy`. That is the
whole protocol: nothing calls a policy's ``predict`` (SB3's own, with SB3's signature, is
the wrapped model's). :func:`record_episode` drives one episode and returns an
:class:`vform_eval.record.EpisodeRecord` of plain arrays, which scores itself
(:meth:`~vform_eval.record.EpisodeRecord.metrics`).
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np
from tqdm import tqdm

from vform_env.env import VFormationEnv
from vform_eval.record import EpisodeRecord

__all__ = ["Policy", "record_episode"]


class Policy(Protocol):
    """What :func:`record_episode` drives: ``reset()`` before the episode, then
    ``act(observations, infos)`` every control step, returning an action per agent
    present. A policy may also expose ``last_report`` (the last step's solve times,
    iterations and cycle time) and ``stats.fallbacks``, which the record keeps."""

    def reset(self) -> None: ...

    def act(self, observations: dict, infos: dict) -> dict: ...


def record_episode(
    env: VFormationEnv,
    policy: Policy,
    seed: int | None = None,
    progress: bool = False,
    description: str = "",
) -> EpisodeRecord:
    """Runs ``policy`` on ``env`` for one episode and records it.

    Args:
        env: A :class:`VFormationEnv` (not a wrapper: the true state is read from it).
        policy: Anything with ``reset()`` and ``act(observations, infos)``.
        seed: Passed to ``env.reset``.
        progress: Show a tqdm progress bar.
        description: The progress bar's label.
    """
    n = len(env.possible_agents)
    observations, infos = env.reset(seed=seed)
    policy.reset()
    poses, measured, targets = [env.true_poses], [env.measured_poses], [env.targets]
    reference = [env.reference.sample(0.0)]
    commands, collisions, rewards, act_time = [], [], [], []
    solve_time, cycle_time, iterations = [], [], []
    terminated = False
    bar = None
    if progress:
        bar = tqdm(total=env.max_steps, desc=description or "episode", unit="step")
    try:
        while env.agents:
            start = time.perf_counter()
            actions = policy.act(observations, infos)
            elapsed = time.perf_counter() - start
            observations, reward, terminations, _, infos = env.step(actions)
            report = getattr(policy, "last_report", None)
            commands.append(env.commands)
            collisions.append([infos[a]["collisions"] for a in env.possible_agents])
            rewards.append([reward[a] for a in env.possible_agents])
            act_time.append(elapsed)
            solve_time.append(np.full(n, np.nan) if report is None else report.solve_time)
            iterations.append(np.zeros(n, dtype=np.int64) if report is None else report.iterations)
            cycle_time.append(elapsed if report is None else report.cycle_time)
            poses.append(env.true_poses)
            measured.append(env.measured_poses)
            targets.append(env.targets)
            reference.append(env.reference.sample(env.time))
            terminated = any(terminations.values())
            if bar is not None:
                bar.update(1)
    finally:
        # Closed on an interrupt too: the bar's last line must come before the error's.
        if bar is not None:
            bar.close()
    fallbacks = getattr(getattr(policy, "stats", None), "fallbacks", None)
    meta = {
        "scenario": env.scenario.name,
        "content_hash": env.scenario.content_hash(),
        "seed": seed,
        "num_robots": n,
        "noise": env.noise,
        "steps": env.steps,
        "fallbacks": dict(fallbacks) if fallbacks is not None else None,
    }
    return EpisodeRecord(
        t=env.config.dt * np.arange(env.steps + 1),
        poses=np.array(poses),
        measured=np.array(measured),
        targets=np.array(targets),
        commands=np.array(commands).reshape(-1, n, 3),
        reference=np.array(reference),
        collisions=np.array(collisions, dtype=np.int64).reshape(-1, n),
        rewards=np.array(rewards).reshape(-1, n),
        act_time=np.array(act_time),
        solve_time=np.array(solve_time).reshape(-1, n),
        cycle_time=np.array(cycle_time),
        iterations=np.array(iterations, dtype=np.int64).reshape(-1, n),
        grid=env.grid,
        robot_radius=env.config.robot_radius,
        agents=list(env.possible_agents),
        leader=env.formation.leader,
        layer=np.asarray(env.formation.layer),
        branch=np.asarray(env.formation.branch),
        goal=env.reference.poses[-1, :2].copy(),
        reference_duration=env.reference.duration,
        goal_tolerance=env.config.goal_tolerance,
        slot_tolerance=env.config.slot_tolerance,
        terminated=terminated,
        extra_obstacles=np.asarray(env.scenario.extra_obstacles, dtype=np.int64).reshape(-1, 4),
        meta=meta,
    )
