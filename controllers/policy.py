"""The DMPC as a policy for the env: ``DMPCPolicy.from_env(env).act(observations, infos)``.

It follows vform's one policy protocol, ``reset()`` and ``act(observations, infos) ->
actions`` (:class:`vform_eval.rollout.Policy`), which is what the evaluation drives.

The policy reads only ``infos`` in the env's layout (measured poses, the local obstacle
cells its mask marks, the nearby robots by index, the leader's reference): everything a
robot would know on real hardware, nothing sliced from observation vectors. Malformed
``infos`` are refused with a ``ValueError`` naming the agent before any solve
(:func:`controllers.infos.read_infos`). Each cycle's per-robot solve times, iterations and
statuses are in ``last_report``; ``stats`` keeps running statistics of them in constant
memory (:class:`controllers.stats.PolicyStats`), however long the controller runs.
"""

from __future__ import annotations

import numpy as np

from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam, Solver, StepReport
from controllers.infos import read_infos
from controllers.local import solve_local, warm_up
from controllers.stats import PolicyStats

__all__ = ["SHARED_WITH_ENV", "DMPCPolicy", "PolicyStats"]

# The quantities the controller and the env both have, under the same name in DMPCConfig and
# vform_env.EnvConfig, and how the controller's value must relate to the env's: the same
# control period; bounds inside the env's action box; obstacle cells looked up no farther and
# no more of them than the env hands out in infos. (r_obs and r_safe are shared names too,
# but the controller may keep a wider berth than the reward's barrier measures.)
SHARED_WITH_ENV = {
    "dt": "==",
    "v_max": "<=",
    "w_max": "<=",
    "obstacle_filter_radius": "<=",
    "max_obstacles": "<=",
}


class DMPCPolicy:
    """The paper's hierarchical virtual-leader DMPC, driving every robot of an env.

    Args:
        agents: Agent names, robot ``i`` first to last.
        team: The :class:`DMPCTeam` to run.
    """

    def __init__(self, agents: list[str], team: DMPCTeam) -> None:
        if len(agents) != team.formation.num_robots:
            raise ValueError(f"{len(agents)} agents for a team of {team.formation.num_robots}")
        if len(set(agents)) != len(agents):
            raise ValueError(f"agent names must be distinct, got {list(agents)}")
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
        for name, relation in SHARED_WITH_ENV.items():
            ours, theirs = getattr(cfg, name), getattr(env_cfg, name)
            fits = abs(ours - theirs) <= 1e-12 if relation == "==" else ours <= theirs + 1e-12
            if not fits:
                raise ValueError(
                    f"DMPCConfig.{name}={ours} must be {relation} the env's {name}={theirs}: "
                    f"pass the same {name} to both (--set and --dmpc)"
                )
        if env_cfg.reference_horizon < cfg.horizon:
            raise ValueError(
                f"the env's reference_horizon={env_cfg.reference_horizon} is shorter than the "
                f"DMPC horizon={cfg.horizon}; pass reference_horizon={cfg.horizon} to the env"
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
        """Commands for every agent, from their ``infos`` (``observations`` are not read).

        Raises:
            ValueError: Naming the agent and the entry when ``infos`` lack an agent, name one
                the policy was not built for, or hold a pose, obstacle cells or their mask,
                nearby robot indices or their mask, or a reference that are malformed or not
                finite (nothing is solved).
        """
        poses, obstacles, reference, nearby = read_infos(
            infos, self.agents, self.index, self.team.formation.leader, self.team.config.horizon
        )
        report = self.team.step(poses, obstacles, reference, nearby)
        self.last_report = report
        self.stats.record(report)
        return {a: report.commands[i].astype(np.float32) for i, a in enumerate(self.agents)}
