"""The DMPC as a policy for the env: ``DMPCPolicy.from_env(env).act(observations, infos)``.

The policy reads only ``infos`` (measured poses, local obstacle cells, the leader's
reference): everything a robot would know on real hardware, nothing sliced from observation
vectors. It records per-robot solve time, iterations, status and fallbacks for every step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam, Solver, StepReport
from controllers.local import solve_local, warm_up

__all__ = ["DMPCPolicy", "PolicyStats"]


@dataclass
class PolicyStats:
    """Per-step records of one episode (lists of per-step arrays).

    Attributes:
        solve_time: ``(N,)`` solver seconds per robot, per step.
        iterations: ``(N,)`` SQP iterations per robot, per step.
        cycle_time: Seconds of the whole DMPC cycle, per step.
        status: Solver status per robot, per step.
        fallbacks: Count of ``"shifted"`` and ``"stopped"`` outcomes, all robots.
    """

    solve_time: list[np.ndarray] = field(default_factory=list)
    iterations: list[np.ndarray] = field(default_factory=list)
    cycle_time: list[float] = field(default_factory=list)
    status: list[tuple[str, ...]] = field(default_factory=list)
    fallbacks: dict[str, int] = field(default_factory=lambda: {"shifted": 0, "stopped": 0})

    def record(self, report: StepReport) -> None:
        self.solve_time.append(report.solve_time)
        self.iterations.append(report.iterations)
        self.cycle_time.append(report.cycle_time)
        self.status.append(report.status)
        for outcome in report.outcome:
            if outcome in self.fallbacks:
                self.fallbacks[outcome] += 1


class DMPCPolicy:
    """The paper's hierarchical virtual-leader DMPC, driving every robot of an env.

    Args:
        agents: Agent names, robot ``i`` first to last.
        team: The :class:`DMPCTeam` to run.
    """

    def __init__(self, agents: list[str], team: DMPCTeam) -> None:
        if len(agents) != team.formation.num_robots:
            raise ValueError(f"{len(agents)} agents for a team of {team.formation.num_robots}")
        self.agents = list(agents)
        self.index = {agent: i for i, agent in enumerate(self.agents)}
        self.team = team
        self.stats = PolicyStats()
        self.last_report: StepReport | None = None

    @classmethod
    def from_env(
        cls,
        env,
        config: DMPCConfig | None = None,
        solver: Solver = solve_local,
        warm: bool = True,
    ) -> DMPCPolicy:
        """A policy for ``env`` (a :class:`vform_env.VFormationEnv`, or a wrapper of one).

        Checks that the controller's model matches the env (control period, input bounds,
        reference horizon) and compiles the solver's kernels unless ``warm`` is False.
        """
        base = getattr(env, "unwrapped", env)
        cfg = DMPCConfig() if config is None else config
        env_cfg = base.config
        if abs(cfg.dt - env_cfg.dt) > 1e-12:
            raise ValueError(f"DMPCConfig.dt={cfg.dt} differs from the env's dt={env_cfg.dt}")
        if cfg.v_max > env_cfg.v_max + 1e-12 or cfg.w_max > env_cfg.w_max + 1e-12:
            raise ValueError(
                f"DMPC bounds (v_max={cfg.v_max}, w_max={cfg.w_max}) exceed the env's action "
                f"space (v_max={env_cfg.v_max}, w_max={env_cfg.w_max})"
            )
        if env_cfg.reference_horizon < cfg.horizon:
            raise ValueError(
                f"the env's reference_horizon={env_cfg.reference_horizon} is shorter than the "
                f"DMPC horizon={cfg.horizon}; pass reference_horizon={cfg.horizon} to the env"
            )
        if cfg.obstacle_filter_radius > env_cfg.local_radius + 1e-12:
            raise ValueError(
                f"DMPCConfig.obstacle_filter_radius={cfg.obstacle_filter_radius} exceeds the "
                f"env's local_radius={env_cfg.local_radius}: pass local_radius to the env"
            )
        if cfg.max_obstacles > env_cfg.local_obstacles:
            raise ValueError(
                f"DMPCConfig.max_obstacles={cfg.max_obstacles} exceeds the env's "
                f"local_obstacles={env_cfg.local_obstacles}: pass local_obstacles to the env"
            )
        if warm:
            warm_up(cfg)
        return cls(list(base.possible_agents), DMPCTeam(base.formation, cfg, solver))

    def reset(self) -> None:
        """Forgets plans, messages and statistics: call at every episode start."""
        self.team.reset()
        self.stats = PolicyStats()
        self.last_report = None

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        """Commands for every agent present, from their ``infos``."""
        missing = [a for a in self.agents if a not in infos]
        if missing:
            raise ValueError(f"infos lack agent(s) {missing}: the DMPC drives the whole team")
        poses = np.array([infos[a]["pose"] for a in self.agents], dtype=float)
        obstacles = [infos[a]["obstacles"] for a in self.agents]
        nearby = [[self.index[b] for b in infos[a].get("nearby", ())] for a in self.agents]
        leader = self.agents[self.team.formation.leader]
        report = self.team.step(poses, obstacles, infos[leader]["reference"], nearby)
        self.last_report = report
        self.stats.record(report)
        return {a: report.commands[i].astype(np.float32) for i, a in enumerate(self.agents)}

    def predict(self, observations: dict, infos: dict) -> tuple[dict[str, np.ndarray], None]:
        """SB3-style ``(actions, state)``: what the shared evaluation code calls."""
        return self.act(observations, infos), None
