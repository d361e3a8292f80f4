"""Roll out any policy on the env and record what happened: the one scoring path for all.

A *policy* is anything with ``reset()`` and ``act(observations, infos) -> actions``
(:class:`vform_model.policy.Policy`, on the model floor so that every package implementing
it can import it; re-exported here): the
:class:`controllers.policy.DMPCPolicy`, the classical controllers of
:mod:`baselines.classic`, SB3 models through :class:`baselines.sb3.SB3Policy`. That is the
whole protocol: nothing calls a policy's ``predict`` (SB3's own, with SB3's signature, is
the wrapped model's). :func:`record_episode` drives one episode and returns an
:class:`vform_eval.record.EpisodeRecord` of plain arrays, which scores itself
(:meth:`~vform_eval.record.EpisodeRecord.metrics`).
"""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from controllers.architectures import traffic_of
from controllers.shield import shield_of
from vform_env.config import env_options, parse_failure
from vform_env.env import VFormationEnv
from vform_eval.record import EpisodeRecord
from vform_model.policy import Policy

__all__ = ["Policy", "env_options", "failure_modes", "record_episode"]


def _per_robot(name: str, values, live: np.ndarray, n: int, fill: float, dtype: type) -> np.ndarray:
    """A policy report's per-robot ``values`` as ``(n,)``: given for every robot or for the
    ``live`` ones only (in their order); the others (failed robots, which did not act) get
    ``fill``."""
    values = np.asarray(values)
    out = np.full(n, fill, dtype=dtype)
    if values.shape == (n,):
        out[live] = values[live]
    elif values.shape == (len(live),):
        out[live] = values
    else:
        raise ValueError(
            f"policy report: {name} has shape {values.shape}, expected ({n},) for every robot "
            f"or ({len(live)},) for the robots acting"
        )
    return out


def failure_modes(env: VFormationEnv) -> np.ndarray:
    """``(N,)`` how each robot failed (``"stop"`` / ``"remove"``), ``""`` if it did not."""
    modes = np.full(len(env.possible_agents), "", dtype="<U6")
    for entry in env.config.failures:
        robot, _, mode = parse_failure(entry)
        if env.failed_at[robot] >= 0:
            modes[robot] = mode
    return modes


def record_episode(
    env: VFormationEnv,
    policy: Policy,
    seed: int | None = None,
    progress: bool = False,
    description: str = "",
) -> EpisodeRecord:
    """Runs ``policy`` on ``env`` for one episode and records it.

    The policy is given the observations and infos of the agents that act next
    (``env.agents``): after a robot fails, the env's step still reports it once (its
    termination), and from then on it is not asked for an action. Per-robot rows of a
    failed robot are padded from then on (:class:`EpisodeRecord`: rewards, collisions and
    iterations 0, solve times NaN; poses, targets and commands are the env's). The moving
    obstacles' centres are recorded after the reset and after each step.

    Args:
        env: A :class:`VFormationEnv` (not a wrapper: the true state is read from it).
        policy: Anything with ``reset()`` and ``act(observations, infos)``.
        seed: Passed to ``env.reset``.
        progress: Show a tqdm progress bar.
        description: The progress bar's label.

    Raises:
        ValueError: The policy reports per-robot solve times or iterations of neither
            ``N`` nor the acting robots' count.
    """
    n = len(env.possible_agents)
    index = env.agent_name_mapping
    observations, infos = env.reset(seed=seed)
    policy.reset()
    poses, measured, targets = [env.true_poses], [env.measured_poses], [env.targets]
    moving = [env.moving_obstacle_positions]
    reference = [env.reference.sample(0.0)]
    commands, collisions, rewards, act_time = [], [], [], []
    solve_time, cycle_time, iterations = [], [], []
    terminated = False
    bar = None
    if progress:
        bar = tqdm(total=env.max_steps, desc=description or "episode", unit="step")
    try:
        while env.agents:
            agents = list(env.agents)
            if len(observations) != len(agents):  # a robot failed last step: it acts no more
                observations = {a: observations[a] for a in agents}
                infos = {a: infos[a] for a in agents}
            live = np.array([index[a] for a in agents], dtype=np.int64)
            start = time.perf_counter()
            actions = policy.act(observations, infos)
            elapsed = time.perf_counter() - start
            observations, reward, terminations, _, infos = env.step(actions)
            report = getattr(policy, "last_report", None)
            commands.append(env.commands)
            collisions.append(
                [infos[a]["collisions"] if a in infos else 0 for a in env.possible_agents]
            )
            rewards.append([reward.get(a, 0.0) for a in env.possible_agents])
            act_time.append(elapsed)
            if report is None:
                solve_time.append(np.full(n, np.nan))
                iterations.append(np.zeros(n, dtype=np.int64))
            else:
                solve_time.append(
                    _per_robot("solve_time", report.solve_time, live, n, np.nan, float)
                )
                iterations.append(_per_robot("iterations", report.iterations, live, n, 0, np.int64))
            cycle_time.append(elapsed if report is None else report.cycle_time)
            poses.append(env.true_poses)
            measured.append(env.measured_poses)
            targets.append(env.targets)
            moving.append(env.moving_obstacle_positions)
            reference.append(env.reference.sample(env.time))
            # The goal ends the episode for everyone; a failure only for the robot that failed.
            terminated = bool(terminations) and all(terminations.values())
            if bar is not None:
                bar.update(1)
    finally:
        # Closed on an interrupt too: the bar's last line must come before the error's.
        if bar is not None:
            if terminated:  # the goal came before the cap: the run is complete, not cut off
                bar.total = bar.n
                bar.refresh()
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
        "env_options": env_options(env, changed_only=True),
    }
    # What an MPC architecture sent and what a shield changed, for the episode (else none).
    for key, summary in (("traffic", traffic_of(policy)), ("shield", shield_of(policy))):
        if summary is not None:
            meta[key] = summary
    if env.scenario.moving_obstacles:
        meta["moving_obstacles"] = [o.as_dict() for o in env.scenario.moving_obstacles]
    fit = env.scenario.fit_for(env.formation_spec, env.config.obstacle_radius)
    if fit.changed:  # which goal slots were blocked and where the V ends instead
        meta["goal_fit"] = fit.as_dict()
    m = len(env.moving)
    spec = env.formation_spec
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
        moving_obstacles=np.array(moving, dtype=float).reshape(len(moving), m, 2),
        moving_obstacle_radius=env.moving_obstacle_radius,
        failed_at=env.failed_at.copy(),
        failure_mode=failure_modes(env),
        formation_spacing=float(spec.spacing),
        formation_half_angle_deg=float(spec.half_angle_deg),
        meta=meta,
    )
