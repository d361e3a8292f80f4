"""Alternative MPC architectures for the V, as policies: what distribution costs.

Four ways to split the same problem (the same cost terms, bounds, horizon and solver
settings, :class:`controllers.DMPCConfig`), each an :class:`ArchitecturePolicy`:

* ``dmpc`` — the paper's layered virtual-leader DMPC: Gauss-Seidel from the leader down,
  each layer waiting for the predictions the layer above published this step
  (:class:`LayeredTeam`, the project's :class:`controllers.dmpc.DMPCTeam`);
* ``dmpc-jacobi`` — every robot solves at once on its neighbours' predictions of the
  previous step, shifted: one communication round per step, no wait for the layer above
  (:class:`JacobiTeam`: the same team, reading every message one step old);
* ``dmpc-flat`` — no virtual-leader layers: the leader solves, then every follower at
  once tracks its slot in the *leader's* predicted frame and receives from the leader
  directly (:class:`FlatTeam`, the team on :func:`flat_formation`);
* ``cmpc`` — one centralised joint problem (:class:`controllers.central.CentralTeam`).

Every policy reads the env's ``infos`` like :class:`controllers.policy.DMPCPolicy` (the
same checks: :func:`controllers.infos.read_infos`), takes the scenario conditions alike —
moving obstacles (``read_moving``), the lossy delayed channel (``read_ages``: Jacobi reads
each link one step older; a flat follower's one link from the leader takes the channel's
draws of its link from its parent, the env modelling the layered V's links; the centre's
links are ideal), failures (the V re-formed by :func:`vform_model.formation.reform`,
checked against the infos' ``parent``, plans kept) — and reports per step, besides the
solve times (``last_report``, ``stats``), its traffic: messages delivered over links,
sequential communication rounds, sequential solve phases and the critical-path compute
time (the solve times along the longest chain of waits), see :class:`ArchitectureReport`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from controllers.central import CentralTeam, warm_up_joint
from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam, Solver, StepReport
from controllers.local import solve_local
from controllers.policy import DMPCPolicy
from controllers.stats import PolicyStats, RunningStats
from vform_model.formation import Formation

__all__ = [
    "ARCHITECTURES",
    "ArchitecturePolicy",
    "ArchitectureReport",
    "ArchitectureStats",
    "FlatTeam",
    "JacobiTeam",
    "LayeredTeam",
    "flat_formation",
    "make_team",
    "traffic_of",
]

ARCHITECTURES = ("dmpc", "dmpc-jacobi", "dmpc-flat", "cmpc")
"""The architectures by name, as ``vform run --policy`` spells them."""


def flat_formation(formation: Formation) -> Formation:
    """The V without virtual-leader layers: every follower's parent is the physical leader,
    its offset its slot in the leader's frame, its one incoming link the leader's."""
    n, lead = formation.num_robots, formation.leader
    parent = np.full(n, lead, dtype=np.int64)
    parent[lead] = -1
    layer = (parent >= 0).astype(np.int64)
    adjacency = np.zeros((n, n), dtype=np.int8)
    followers = np.flatnonzero(parent >= 0)
    adjacency[followers, lead] = 1
    for array in (parent, layer, adjacency):
        array.setflags(write=False)
    return dataclasses.replace(formation, parent=parent, layer=layer, adjacency=adjacency)


def _links(formation: Formation, mode: str) -> int:
    return sum(len(formation.neighbours(i, mode)) for i in range(formation.num_robots))


def _critical_path(phases: list[list[int]], solve_time: np.ndarray) -> float:
    """Sum over sequential phases of the slowest solve in each [s]."""
    times = np.asarray(solve_time, dtype=float)
    return float(sum(np.nanmax(times[p], initial=0.0) for p in phases if len(p)))


@dataclass(frozen=True)
class ArchitectureReport(StepReport):
    """A :class:`controllers.dmpc.StepReport` with the step's traffic.

    Attributes:
        messages: Messages delivered over links this step (a predicted horizon, or for
            ``cmpc`` a pose up or a command down; each receiver of a broadcast counts).
        rounds: Sequential communication rounds within the step (a robot waiting for a
            message sent this step adds one).
        phases: Sequential solve phases within the step.
        latency: Critical-path compute time: the sum over phases of the slowest solve [s]
            (what the step takes with every robot on its own processor).
    """

    messages: int = 0
    rounds: int = 0
    phases: int = 0
    latency: float = 0.0


@dataclass
class ArchitectureStats(PolicyStats):
    """:class:`controllers.stats.PolicyStats` with running traffic statistics."""

    messages: RunningStats = field(default_factory=RunningStats)
    rounds: RunningStats = field(default_factory=RunningStats)
    phases: RunningStats = field(default_factory=RunningStats)
    latency: RunningStats = field(default_factory=RunningStats)

    def record(self, report: ArchitectureReport) -> None:
        super().record(report)
        self.messages.add(report.messages)
        self.rounds.add(report.rounds)
        self.phases.add(report.phases)
        self.latency.add(report.latency)

    def traffic(self) -> dict[str, float]:
        """Mean messages, rounds, phases and critical-path time [s] per step."""
        return {
            "messages_per_step": self.messages.mean,
            "rounds_per_step": self.rounds.mean,
            "phases_per_step": self.phases.mean,
            "latency_per_step_s": self.latency.mean,
        }


def _layered_traffic(formation: Formation, mode: str, solve_time) -> tuple[int, int, int, float]:
    layers = formation.layers()
    return _links(formation, mode), len(layers) - 1, len(layers), _critical_path(layers, solve_time)


class LayeredTeam:
    """The paper's layered Gauss-Seidel DMPC (:class:`controllers.dmpc.DMPCTeam`).

    Args:
        formation: The V (the env's layered topology).
        config: Cost and solver settings shared by every robot.
        solver: The local solver.
        history: Messages the bus keeps per sender (the channel's delay + 2).
        inner: The :class:`DMPCTeam` to drive (default: a new one).
    """

    def __init__(
        self,
        formation: Formation,
        config: DMPCConfig,
        solver: Solver = solve_local,
        history: int = 2,
        inner: DMPCTeam | None = None,
    ) -> None:
        self.formation, self.config, self.solver, self.history = formation, config, solver, history
        self.inner = self._team(formation) if inner is None else inner

    def _team(self, formation: Formation) -> DMPCTeam:
        return DMPCTeam(self._topology(formation), self.config, self.solver, self.history)

    def _topology(self, formation: Formation) -> Formation:
        """The topology the team runs on for the layered V ``formation``."""
        return formation

    def _ages(self, ages: list[dict[int, int]] | None) -> list[dict[int, int]] | None:
        """The ages the team reads, from the env's (per robot, ``{neighbour: age}``)."""
        return ages

    def reset(self) -> None:
        self.inner.reset()

    def reformed(self, formation: Formation, where: dict[int, int]) -> LayeredTeam:
        """The team flying ``formation`` (the re-formed layered V), plans and messages kept."""
        inner = self.inner.reformed(self._topology(formation), where)
        return type(self)(formation, self.config, self.solver, self.history, inner)

    def step(self, poses, obstacles, reference, nearby=None, ages=None, moving=None, fixed=None):
        """One cycle: :meth:`controllers.dmpc.DMPCTeam.step` with :meth:`_ages`."""
        return self.inner.step(poses, obstacles, reference, nearby, self._ages(ages), moving, fixed)

    def traffic(self, solve_time: np.ndarray) -> tuple[int, int, int, float]:
        """``(messages, rounds, phases, latency)`` of a step with these solve times."""
        return _layered_traffic(self.formation, self.config.consensus_neighbours, solve_time)


class JacobiTeam(LayeredTeam):
    """Every robot at once, on its neighbours' predictions of the previous step.

    The layered team, whose every robot reads each message one step older than the
    channel delivered it (``age + 1``; perfect delivery: age 1): what it would hold if all
    solved simultaneously and exchanged once per step. One solve phase, one round; the
    inner team's silence timeout is one step longer, so that a robot holds after the same
    channel silence as the layered DMPC, and its bus keeps one message more.
    """

    def _team(self, formation):
        config = self.config.replace(silence_timeout=self.config.silence_timeout + 1)
        return DMPCTeam(formation, config, self.solver, self.history + 1)

    def _ages(self, ages):
        mode = self.config.consensus_neighbours
        out = []
        for i in range(self.formation.num_robots):
            links = {}
            for j in self.formation.neighbours(i, mode):
                age = 0 if ages is None else ages[i].get(j, -1)
                links[j] = -1 if age < 0 else age + 1
            out.append(links)
        return out

    def traffic(self, solve_time):
        everyone = list(range(self.formation.num_robots))
        messages = _links(self.formation, self.config.consensus_neighbours)
        return messages, 1, 1, _critical_path([everyone], solve_time)


class FlatTeam(LayeredTeam):
    """The leader, then every follower at once on the leader's prediction of this step.

    The layered team on :func:`flat_formation`: each follower's formation term tracks its
    slot in the leader's predicted frame and its consensus term keeps its desired
    distance to the leader. Over the env's channel (which models the layered V's links),
    a follower's link from the leader takes the delays and losses of its link from its
    parent; that needs ``consensus_neighbours="in"`` (no link back to the leader).
    """

    def _topology(self, formation):
        return flat_formation(formation)

    def _ages(self, ages):
        if ages is None:
            return None
        if self.config.consensus_neighbours != "in":
            raise ValueError(_FLAT_CHANNEL)
        lead, parent = self.formation.leader, self.formation.parent
        return [
            {} if i == lead else {lead: ages[i].get(int(parent[i]), -1)}
            for i in range(self.formation.num_robots)
        ]

    def traffic(self, solve_time):
        flat = self._topology(self.formation)
        messages, _, phases, latency = _layered_traffic(
            flat, self.config.consensus_neighbours, solve_time
        )
        return messages, 1, phases, latency


_FLAT_CHANNEL = (
    "dmpc-flat over a lossy or delayed channel needs consensus_neighbours='in': the env "
    "models no link from a follower to the leader"
)


def make_team(
    architecture: str,
    formation: Formation,
    config: DMPCConfig,
    solver: Solver = solve_local,
    history: int = 2,
):
    """The team of ``architecture`` (one of :data:`ARCHITECTURES`) for ``formation``."""
    if architecture == "cmpc":
        return CentralTeam(formation, config)
    teams = {"dmpc": LayeredTeam, "dmpc-jacobi": JacobiTeam, "dmpc-flat": FlatTeam}
    if architecture not in teams:
        raise ValueError(
            f"unknown architecture {architecture!r}; choose from {', '.join(ARCHITECTURES)}"
        )
    return teams[architecture](formation, config, solver, history)


def traffic_of(policy) -> dict[str, float] | None:
    """Mean traffic per step of a policy since its reset (:meth:`ArchitectureStats.traffic`);
    for a :class:`controllers.policy.DMPCPolicy`, the layered DMPC's count for the V it
    flies now (messages, rounds and phases do not depend on the step), the critical path of
    its last step; ``None`` for any other policy."""
    stats = getattr(policy, "stats", None)
    if isinstance(stats, ArchitectureStats):
        return stats.traffic() if stats.steps else None
    if isinstance(policy, DMPCPolicy):
        team = policy.team
        report = policy.last_report
        solve = np.zeros(team.formation.num_robots) if report is None else report.solve_time
        messages, rounds, phases, latency = _layered_traffic(
            team.formation, team.config.consensus_neighbours, solve
        )
        return {
            "messages_per_step": float(messages),
            "rounds_per_step": float(rounds),
            "phases_per_step": float(phases),
            "latency_per_step_s": latency,
        }
    return None


class ArchitecturePolicy(DMPCPolicy):
    """One of the :data:`ARCHITECTURES` driving every robot of an env.

    :class:`controllers.policy.DMPCPolicy` (the same infos reading, re-forming after
    failures, ``reset()``, ``last_report``, ``stats``) driving another team, with the
    traffic added to each report. Build it with :meth:`from_env`.

    Args:
        agents: Agent names, robot ``i`` first to last.
        team: The team to run (:func:`make_team`).
        architecture: Its name.
        channel: Whether the env's channel can delay or lose messages (ages are read).
    """

    _stats_class = ArchitectureStats

    def __init__(self, agents: list[str], team, architecture: str, channel: bool = False) -> None:
        super().__init__(agents, team, channel)
        self.architecture = architecture
        self._name = architecture  # in its error messages
        self.last_report: ArchitectureReport | None = None

    @classmethod
    def from_env(
        cls,
        env,
        architecture: str = "dmpc",
        config: DMPCConfig | None = None,
        solver: Solver = solve_local,
        warm: bool = True,
    ) -> ArchitecturePolicy:
        """A policy of ``architecture`` for ``env`` with every check of
        :meth:`controllers.policy.DMPCPolicy.from_env` (model and env agree, reference long
        enough, kernels compiled unless ``warm`` is False)."""
        if architecture not in ARCHITECTURES:
            raise ValueError(
                f"unknown architecture {architecture!r}; choose from {', '.join(ARCHITECTURES)}"
            )
        checked = DMPCPolicy.from_env(env, config, solver, warm)
        cfg, formation = checked.team.config, checked.team.formation
        base = getattr(env, "unwrapped", env)
        history = base.config.comm_delay + 2
        if architecture == "dmpc-flat" and checked.channel and cfg.consensus_neighbours != "in":
            raise ValueError(_FLAT_CHANNEL)
        if architecture == "cmpc" and warm:
            warm_up_joint(cfg)
        team = make_team(architecture, formation, cfg, solver, history)
        return cls(checked.agents, team, architecture, checked.channel)

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        """Commands for every agent, from their ``infos`` (``observations`` are not read);
        malformed infos raise the ``ValueError`` of :meth:`DMPCPolicy.act`."""
        report = self._cycle(infos)
        messages, rounds, phases, latency = self.team.traffic(report.solve_time)
        report = ArchitectureReport(
            **{f.name: getattr(report, f.name) for f in dataclasses.fields(StepReport)},
            messages=messages,
            rounds=rounds,
            phases=phases,
            latency=latency,
        )
        self.last_report = report
        self.stats.record(report)
        return {a: report.commands[k].astype(np.float32) for k, a in enumerate(self.active)}
