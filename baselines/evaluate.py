"""Roll out any policy on the env and record what happened: the one scoring path for all.

A *policy* is anything with ``reset()`` and ``act(observations, infos) -> actions`` (the
:class:`controllers.policy.DMPCPolicy`, the classical controllers, SB3 models through
:class:`baselines.sb3.SB3Policy`). :func:`record_episode` drives one episode and returns an
:class:`EpisodeRecord` of plain arrays; :func:`episode_metrics` scores it. Every number is a
function of the record alone, which is what ``run.npz`` stores.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from vform_env.env import VFormationEnv
from vform_env.gridmap import GridMap
from vform_env.metrics import episode_metrics as _episode_metrics

__all__ = ["EpisodeRecord", "Policy", "RunFormatError", "episode_metrics", "record_episode"]


class RunFormatError(ValueError):
    """A record (or the ``run.npz`` it was read from) that is not a valid episode: the
    message names the file, where known, and what is wrong."""


def _array(name: str, value: Any, shape: tuple[int, ...], kind: str = "real") -> np.ndarray:
    """``value`` as an array of ``shape`` (``-1``: any length) and ``kind`` (``real``:
    integer or float, ``int``: integer or bool)."""
    array = np.asarray(value)
    allowed = "biu" if kind == "int" else "biuf"
    if array.dtype.kind not in allowed:
        what = "integers" if kind == "int" else "real numbers"
        raise RunFormatError(f"{name} must hold {what}, got dtype {array.dtype}")
    if array.ndim != len(shape) or any(
        want not in (-1, got) for want, got in zip(shape, array.shape, strict=True)
    ):
        dims = ["*" if d == -1 else str(d) for d in shape]
        expected = "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"
        raise RunFormatError(f"{name} has shape {array.shape}, expected {expected}")
    return array


def _finite(name: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise RunFormatError(f"{name} is not finite at index {where} ({array[where]})")


def _non_negative(name: str, array: np.ndarray) -> None:
    if array.size and array.min() < 0:
        where = tuple(int(i) for i in np.argwhere(array < 0)[0])
        raise RunFormatError(f"{name} is negative at index {where} ({array[where]})")


def _scalar(name: str, value: Any, kind: type) -> Any:
    array = np.asarray(value)
    if array.shape != () or array.dtype.kind not in {bool: "b", int: "iu"}.get(kind, "iuf"):
        got = (
            f"{array.item()!r} ({array.dtype})"
            if array.shape == ()
            else f"an array of shape {array.shape}"
        )
        raise RunFormatError(f"{name} must be a single {kind.__name__}, got {got}")
    return kind(array)


class Policy(Protocol):
    """What :func:`record_episode` drives."""

    def reset(self) -> None: ...

    def act(self, observations: dict, infos: dict) -> dict: ...


@dataclass
class EpisodeRecord:
    """One episode, as arrays (``T`` control steps, ``N`` robots).

    Attributes:
        t: ``(T + 1,)`` times [s].
        poses: ``(T + 1, N, 3)`` true poses.
        measured: ``(T + 1, N, 3)`` measured poses the policy saw.
        targets: ``(T + 1, N, 3)`` desired poses (errors are measured against these).
        commands: ``(T, N, 3)`` applied (clipped) commands.
        reference: ``(T + 1, 3)`` the leader's reference pose.
        collisions: ``(T, N)`` contacts that began at each step.
        rewards: ``(T, N)`` rewards.
        act_time: ``(T,)`` wall time of each ``policy.act`` call [s].
        solve_time: ``(T, N)`` per-robot solver time [s] (NaN for policies without one).
        cycle_time: ``(T,)`` DMPC cycle time [s] (``act_time`` for other policies).
        iterations: ``(T, N)`` solver iterations (zeros for policies without one).
        grid: The map.
        robot_radius: Disc radius [map units].
        agents: Agent names.
        leader: Leader index.
        layer: ``(N,)`` each robot's layer in the topology (0 for the leader).
        branch: ``(N,)`` +1 left branch, -1 right branch, 0 leader.
        goal: ``(2,)`` the leader's goal.
        reference_duration: When the reference ends [s].
        goal_tolerance: Termination tolerance of the leader [map units].
        slot_tolerance: Termination tolerance of the followers [map units].
        terminated: Whether the episode ended at the goal.
        meta: Free-form facts (scenario, seed, policy, fallbacks, content hash).
    """

    t: np.ndarray
    poses: np.ndarray
    measured: np.ndarray
    targets: np.ndarray
    commands: np.ndarray
    reference: np.ndarray
    collisions: np.ndarray
    rewards: np.ndarray
    act_time: np.ndarray
    solve_time: np.ndarray
    cycle_time: np.ndarray
    iterations: np.ndarray
    grid: GridMap
    robot_radius: float
    agents: list[str]
    leader: int
    layer: np.ndarray
    branch: np.ndarray
    goal: np.ndarray
    reference_duration: float
    goal_tolerance: float
    slot_tolerance: float
    terminated: bool
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Checks shapes, dtypes and the values metrics rely on (linear in the record's size,
        a small fraction of a step's cost); raises :class:`RunFormatError`."""
        t = _array("t", self.t, (-1,))
        if len(t) < 1:
            raise RunFormatError("t is empty (a record holds at least the start time)")
        _finite("t", t)
        steps = np.diff(t)
        if steps.size and steps.min() <= 0:
            k = int(np.argmax(steps <= 0))
            raise RunFormatError(
                f"t is not increasing: t[{k + 1}] = {t[k + 1]} after t[{k}] = {t[k]}"
            )
        if isinstance(self.agents, str | bytes) or not all(isinstance(a, str) for a in self.agents):
            raise RunFormatError(f"agents must be a list of names, got {self.agents!r}")
        n, T = len(self.agents), len(t) - 1
        if n < 1 or len(set(self.agents)) != n:
            raise RunFormatError(f"agents must be distinct names, at least one: {self.agents}")
        for name in ("poses", "measured", "targets"):
            _finite(name, _array(name, getattr(self, name), (T + 1, n, 3)))
        _finite("reference", _array("reference", self.reference, (T + 1, 3)))
        _finite("commands", _array("commands", self.commands, (T, n, 3)))
        _non_negative("collisions", _array("collisions", self.collisions, (T, n), "int"))
        _array("rewards", self.rewards, (T, n))  # no metric reads them
        _non_negative("iterations", _array("iterations", self.iterations, (T, n), "int"))
        for name in ("act_time", "cycle_time"):
            array = _array(name, getattr(self, name), (T,))
            _finite(name, array)
            _non_negative(name, array)
        solve = _array("solve_time", self.solve_time, (T, n))
        # All NaN: a policy without a solver (record_episode's convention); else all real.
        if not np.isnan(solve).all():
            _finite("solve_time", solve)
            _non_negative("solve_time", solve)
        for name in ("layer", "branch"):
            _array(name, getattr(self, name), (n,), "int")
        _finite("goal", _array("goal", self.goal, (2,)))
        if not isinstance(self.grid, GridMap):
            raise RunFormatError(f"grid must be a GridMap, got {type(self.grid).__name__}")
        for name in ("robot_radius", "goal_tolerance", "slot_tolerance"):
            value = _scalar(name, getattr(self, name), float)
            if not (np.isfinite(value) and value > 0):
                raise RunFormatError(f"{name} must be a finite number > 0, got {value}")
        duration = _scalar("reference_duration", self.reference_duration, float)
        if not (np.isfinite(duration) and duration >= 0):
            raise RunFormatError(f"reference_duration must be finite and >= 0, got {duration}")
        leader = _scalar("leader", self.leader, int)
        if not 0 <= leader < n:
            raise RunFormatError(f"leader must be an index in [0, {n - 1}], got {leader}")
        _scalar("terminated", self.terminated, bool)

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as named arrays (the layout of ``run.npz``)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "grid":
                out["grid"] = value.occupancy
                out["resolution"] = np.float64(value.resolution)
                out["origin"] = np.asarray(value.origin, dtype=float)
            elif f.name == "meta":
                continue
            else:
                out[f.name] = np.asarray(value)
        return out

    @classmethod
    def array_names(cls) -> frozenset[str]:
        """The names :meth:`arrays` writes (the arrays of ``run.npz`` but ``extra_obstacles``)."""
        return frozenset({f.name for f in fields(cls)} - {"meta"} | {"resolution", "origin"})

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], meta: dict | None = None) -> EpisodeRecord:
        """Inverse of :meth:`arrays`.

        Raises:
            RunFormatError: A missing array, or one of the wrong shape, type or values.
        """
        missing = sorted(cls.array_names() - set(data))
        if missing:
            raise RunFormatError(f"missing array(s) {', '.join(map(repr, missing))}")
        values = {}
        for f in fields(cls):
            if f.name == "grid":
                origin = _array("origin", data["origin"], (2,))
                resolution = _scalar("resolution", data["resolution"], float)
                try:  # GridMap checks its own arrays
                    values["grid"] = GridMap(
                        data["grid"], resolution, (float(origin[0]), float(origin[1]))
                    )
                except ValueError as exc:
                    raise RunFormatError(f"grid: {exc}") from None
            elif f.name == "meta":
                values["meta"] = dict(meta or {})
            elif f.name == "agents":
                agents = np.asarray(data["agents"])
                if agents.ndim != 1 or agents.dtype.kind not in "US":
                    raise RunFormatError(
                        f"agents must be a list of names, got dtype {agents.dtype} "
                        f"with shape {agents.shape}"
                    )
                values["agents"] = [str(a) for a in agents]
            elif f.name in (
                "robot_radius",
                "reference_duration",
                "goal_tolerance",
                "slot_tolerance",
            ):
                values[f.name] = _scalar(f.name, data[f.name], float)
            elif f.name == "leader":
                values["leader"] = _scalar("leader", data["leader"], int)
            elif f.name == "terminated":
                values["terminated"] = _scalar("terminated", data["terminated"], bool)
            else:
                values[f.name] = np.asarray(data[f.name])
        return cls(**values)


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
        meta=meta,
    )


def episode_metrics(record: EpisodeRecord) -> dict:
    """Every metric of one episode (see :func:`vform_env.metrics.episode_metrics`), plus
    ``compute_time_per_step_s`` (mean wall time of ``policy.act``)."""
    metrics = _episode_metrics(
        t=record.t,
        poses=record.poses,
        targets=record.targets,
        collisions=record.collisions,
        grid=record.grid,
        robot_radius=record.robot_radius,
        agents=record.agents,
        leader=record.leader,
        goal=record.goal,
        reference_duration=record.reference_duration,
        goal_tolerance=record.goal_tolerance,
        slot_tolerance=record.slot_tolerance,
        commands=record.commands,
        # Table 3 only for policies that report solver times (the DMPC).
        solve_time=record.solve_time if np.isfinite(record.solve_time).all() else None,
        cycle_time=record.cycle_time,
    )
    metrics["compute_time_per_step_s"] = (
        float(np.mean(record.act_time)) if len(record.act_time) else 0.0
    )
    return metrics
