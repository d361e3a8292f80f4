"""The DMPC as a policy for the env: ``DMPCPolicy.from_env(env).act(observations, infos)``.

It follows vform's one policy protocol, ``reset()`` and ``act(observations, infos) ->
actions`` (:class:`vform_model.policy.Policy`), which is what the evaluation drives.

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
from controllers.infos import read_ages, read_infos, read_moving
from controllers.local import solve_local, warm_up
from controllers.stats import PolicyStats
from vform_model.formation import reform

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
    "robot_radius": "==",
}


class DMPCPolicy:
    """The paper's hierarchical virtual-leader DMPC, driving every robot of an env.

    Besides poses, cells, nearby robots and the reference, it reads from ``infos`` what the
    env's scenario conditions give every policy alike: the sensed moving obstacles
    (``moving_*``, predicted at constant velocity), and, when the env's channel delays or
    loses messages (``channel``), each link's ``neighbour_age``, which drives its message
    bus. When agents leave the infos (robots failed) it re-forms the V of the others by the
    env's rule (:func:`vform_model.formation.reform`, checked against the infos' ``parent``)
    and goes on without a restart.

    Args:
        agents: Agent names, robot ``i`` first to last.
        team: The :class:`DMPCTeam` to run.
        channel: Whether the env's channel can delay or lose messages (then ages are read).
    """

    # Names this policy in its error messages; its running statistics (subclasses that
    # report more per step keep more).
    _name = "DMPCPolicy"
    _stats_class = PolicyStats

    def __init__(self, agents: list[str], team: DMPCTeam, channel: bool = False) -> None:
        if len(agents) != team.formation.num_robots:
            raise ValueError(f"{len(agents)} agents for a team of {team.formation.num_robots}")
        if len(set(agents)) != len(agents):
            raise ValueError(f"agent names must be distinct, got {list(agents)}")
        self.agents = list(agents)
        self.index = {agent: i for i, agent in enumerate(self.agents)}
        self.channel = bool(channel)
        self._full_team = self.team = team
        self._use(team, list(range(len(self.agents))))
        self.stats = self._stats_class()
        self.last_report: StepReport | None = None

    def _use(self, team: DMPCTeam, members: list[int]) -> None:
        """Drives ``team``, whose robot ``k`` is robot ``members[k]`` of the env."""
        self.team, self.members = team, members
        self.active = [self.agents[i] for i in members]
        self._local = {i: k for k, i in enumerate(members)}
        self._local_index = {a: k for k, a in enumerate(self.active)}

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
        robot radius, reference horizon) and compiles the solver's kernels unless ``warm``
        is False. The bus keeps as many messages as the env's channel delay needs.
        """
        base = getattr(env, "unwrapped", env)
        # The paper's controller at the env's length scale, unless given one.
        cfg = (
            DMPCConfig(length_scale=getattr(base, "length_scale", 1.0))
            if config is None
            else config
        )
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
        channel = env_cfg.comm_delay > 0 or env_cfg.comm_loss > 0
        team = DMPCTeam(base.formation, cfg, solver, history=env_cfg.comm_delay + 2)
        return cls(list(base.possible_agents), team, channel)

    def reset(self) -> None:
        """Forgets plans, messages and statistics: call at every episode start."""
        self._use(self._full_team, list(range(len(self.agents))))
        self.team.reset()
        self.stats = self._stats_class()
        self.last_report = None

    def _reform(self, infos: dict) -> None:
        """Re-forms the team of the agents still in ``infos`` (the others failed)."""
        unknown = [a for a in infos if a not in self.index]
        if unknown:
            raise ValueError(
                f"{self._name}: infos name agent(s) {unknown} this policy does not drive"
            )
        alive = [self.index[a] for a in self.active if a in infos]
        if len(alive) < 2:
            raise ValueError(f"{self._name}: infos hold {len(alive)} of the team's agents")
        formation, members = reform(self._full_team.formation.spec, alive)
        members = [int(i) for i in members]
        for k, i in enumerate(members):
            parent = formation.parent[k]
            expected = -1 if parent < 0 else members[parent]
            given = infos[self.agents[i]].get("parent", expected)
            if int(given) != expected:
                missing = [a for a in self.active if a not in infos]
                raise ValueError(
                    f"{self._name}: infos lack agent(s) {missing}, but they are not robots that "
                    f"failed: infos[{self.agents[i]!r}]['parent'] is {int(given)}, where the V "
                    f"the others re-form (vform_model.formation.reform) gives {expected}"
                )
        where = {self._local[i]: k for k, i in enumerate(members)}
        self._use(self.team.reformed(formation, where), members)

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        """Commands for every agent, from their ``infos`` (``observations`` are not read).

        Raises:
            ValueError: Naming the agent and the entry when ``infos`` lack an agent, name one
                the policy was not built for, or hold a pose, obstacle cells or their mask,
                nearby robot indices or their mask, or a reference that are malformed or not
                finite (nothing is solved).
        """
        report = self._cycle(infos)
        self.last_report = report
        self.stats.record(report)
        commands = report.commands.astype(np.float32)  # one conversion, rows handed out
        return {a: commands[k] for k, a in enumerate(self.active)}

    def _cycle(self, infos: dict) -> StepReport:
        """One control cycle of the team from ``infos`` (re-formed first if agents left)."""
        shrunk = isinstance(infos, dict) and 2 <= len(infos) < len(self.active)
        if shrunk and all(a in self._local_index for a in infos):
            self._reform(infos)
        team, members = self.team, self.members
        poses, obstacles, reference, nearby = read_infos(
            infos,
            self.active,
            self._local_index,
            team.formation.leader,
            team.config.horizon,
            indices=members,
            num_indices=len(self.agents),
        )
        rows = [infos[a] for a in self.active]
        fixed = None
        if len(members) < len(self.agents):
            nearby, fixed = self._split_nearby(rows, nearby)
        ages = read_ages(rows, self.active, self._local) if self.channel else None
        moving = read_moving(rows, self.active)
        return team.step(poses, obstacles, reference, nearby, ages, moving, fixed)

    def _split_nearby(self, rows: list, nearby: list[list[int]]):
        """Nearby robots in the team's indices, and the poses of those out of it (failed)."""
        local, inside, fixed = self._local, [], []
        for row, seen in zip(rows, nearby, strict=True):
            inside.append([local[j] for j in seen if j in local])
            index = np.asarray(row["nearby_index"])
            poses = np.asarray(row.get("nearby_poses", np.zeros((len(index), 3))), dtype=float)
            fixed.append(
                [poses[s] for s in range(len(index)) if index[s] in seen and index[s] not in local]
            )
        return inside, fixed
