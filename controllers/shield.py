"""The DMPC as a safety shield for any policy: a one-step MPC safety filter.

``ShieldedPolicy.from_env(env, inner)`` drives every robot of an env with another policy's
commands, filtered. Every control step:

1. the inner policy acts (``inner.act(observations, infos)``); each robot's command ``u``
   is clipped into the DMPC's input box;
2. every robot, in the DMPC's layered order, solves its local problem with the tracking
   replaced by a pull toward ``u``::

       min_V  sum_h c_h |V[h] - u|^2_D  +  sum_{h=1..H} (obstacle barrier + separation barrier)
       s.t.   -v_max <= vx, vy <= v_max,  |w| <= w_max

   ``D = diag(q_v, q_v, q_w)`` (:class:`ShieldConfig`: ``weight / v_max^2`` and
   ``turn_weight / w_max^2``, a change measured in its bound), ``c_0 = 1`` and
   ``c_h = tail`` for the later commands; the barriers are the DMPC's
   (:mod:`controllers.shield_cost`: its kernel with the formation, consensus, effort and
   terminal weights at zero) on the robot's obstacle cells, the nearby robots (the
   predicted plans their shields published on the DMPC's message bus where they are
   topology neighbours, driven by the env's message ages like the DMPC's, else their
   measured poses held) and the sensed moving obstacles (constant velocity, the DMPC's
   margin);
3. it applies the first command ``V[0]`` and publishes its predicted states.

Why the later commands are pulled toward ``u`` as hard as the first (``tail`` = 1) rather
than left free or pulled toward zero: the inner policy gives one command, and holding it is
the only intent the shield knows, so the shield's plan is the safe plan closest to "``u``
held" (the nominal input of a predictive safety filter). The published plan is then what
the robot will most likely do (the other robots' separation barriers read it), and a policy
heading into an obstacle is deflected a few steps ahead rather than at the last one.
Pulled toward zero (an effort term), the shield would slow every command in the barriers'
band. Left free or nearly (``tail`` = 0 or 0.1), the later commands are held mostly by the
barriers' curvature, a worse-conditioned SQP model: measured (seed 0, one episode each,
2 shared cores) behind the potential-field policy on ``paper``, ``forest``, ``corridor``,
``maze`` and ``warehouse`` and the random policy on ``paper`` and ``corridor``, the
shield's solves took 1.2-2.5x as long as with ``tail`` = 1, behind the random policy it
changed 15-16 % of the commands instead of 11 %, and collisions were 0 for all three.

Why the turn rate is weighed like the speeds (both changes measured in their bounds, 10
each): the commands are body-frame, so turning the robot rotates every later command of
the plan, and a cheap turn was the shield's way around a barrier. At ``1 / (rad/s)^2``
(0.6 in the bound's units) the potential-field V behind the shield flew 17-20 degrees off
its headings on average on ``paper`` and ``forest`` (0.3 unshielded); at 10, 1.0-2.5.

Why 20 SQP iterations (:attr:`ShieldConfig.max_iterations`) and not the DMPC's 5: the DMPC
starts each solve from its previous plan, shifted, which is nearly optimal; the shield
starts from the policy's command, which may head straight into a barrier. With 5, the
potential-field V squeezed through the ``paper`` scenario's gap collided 8 times (the
shield's solves stopped short of their optimum) and on ``forest`` it stalled short of the
goal; with 20, no collision on either and the goal on ``forest``.

Minimal invasiveness: each solve starts from ``u`` held over the horizon. Where no
barrier reaches (every obstacle cell beyond ``safety_radius``, every robot beyond
``separation_safety_radius``, over the plan) the gradient there is zero and the SQP stops
at once: the command passes bit for bit. Elsewhere the barriers trade against the pull;
they grow steeply as a robot nears ``obstacle_radius`` (``collision_cost`` is added inside
it) or ``separation_radius``, so close to a collision the barriers win. The margins are
the DMPC's: ``obstacle_radius`` (2.5 at the paper's scale) from a cell's centre is far
more than a robot's contact distance, so the shield steers any policy well clear of the
cells, and changes its commands wherever a cell is within ``safety_radius`` (4).

The shield reads only ``infos`` (like :class:`controllers.policy.DMPCPolicy`, whose
reading, checks, re-forming after failures and statistics it inherits) and the inner
policy's commands; it exchanges its plans over the env's channel as the DMPC does, which
is legitimate: it runs on each robot like the DMPC. It runs the DMPC team's per-robot loop
(:class:`controllers.dmpc.DMPCTeam` with a per-robot solver,
:func:`controllers.shield_cost.solve_shield`), not the compiled whole-step path, and the
DMPC's fallbacks when a solve fails (previous plan shifted, then a stop). Per step,
:class:`ShieldReport` says which commands it changed (``|u_shield - u|_inf >
change_tolerance * bound``) and by how much; :class:`ShieldStats` keeps the counts since
the reset (one episode), :func:`shield_of` summarises them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from controllers.config import DMPCConfig
from controllers.dmpc import DMPCTeam, StepReport
from controllers.policy import DMPCPolicy
from controllers.problem import LocalProblem
from controllers.shield_cost import pull_weights, shield_parameters, solve_shield
from controllers.sqp import SolveResult
from controllers.stats import PolicyStats, RunningStats
from vform_model.formation import Formation

__all__ = [
    "ShieldConfig",
    "ShieldReport",
    "ShieldSolver",
    "ShieldStats",
    "ShieldTeam",
    "ShieldedPolicy",
    "shield_of",
]


@dataclass(frozen=True)
class ShieldConfig:
    """Weights of the shield's pull toward the policy's command, and what counts as a change.

    Attributes:
        weight: Weight on the squared change of ``vx`` and of ``vy`` of the first command,
            each measured in units of ``v_max``: ``q_v = weight / v_max^2`` [cost units],
            > 0. Measured in the bounds, it means the same at any length scale.
        turn_weight: Weight on the squared change of ``w`` in units of ``w_max``: ``q_w =
            turn_weight / w_max^2`` [cost units], > 0 (module docstring: why as large as
            ``weight``).
        tail: Fraction of both weights on the later commands of the horizon, in ``[0, 1]``
            (module docstring: why 1).
        change_tolerance: A command counts as changed when it moved by more than this
            fraction of its bound (``v_max`` or ``w_max``) in some component, in ``(0, 1)``.
        max_iterations: SQP iterations per solve, an integer >= 1; replaces the DMPC's
            ``max_iterations`` (module docstring: why more than the DMPC's 5).
    """

    weight: float = 10.0
    turn_weight: float = 10.0
    tail: float = 1.0
    change_tolerance: float = 1e-3
    max_iterations: int = 20

    def __post_init__(self) -> None:
        checks = {
            "weight": lambda v: v > 0,
            "turn_weight": lambda v: v > 0,
            "tail": lambda v: 0 <= v <= 1,
            "change_tolerance": lambda v: 0 < v < 1,
        }
        wanted = {
            "weight": "> 0",
            "turn_weight": "> 0",
            "tail": "in [0, 1]",
            "change_tolerance": "in (0, 1)",
        }
        iterations = self.max_iterations
        if not (isinstance(iterations, int) and not isinstance(iterations, bool)) or iterations < 1:
            raise ValueError(
                f"ShieldConfig.max_iterations must be an integer >= 1, got {iterations!r}"
            )
        for name, ok in checks.items():
            value = getattr(self, name)
            real = isinstance(value, int | float) and not isinstance(value, bool)
            if not (real and math.isfinite(value) and ok(value)):
                raise ValueError(f"ShieldConfig.{name} must be {wanted[name]}, got {value!r}")

    def pull(self, config: DMPCConfig) -> np.ndarray:
        """``(3 H,)`` pull weights for the DMPC's ``config`` (its horizon and bounds)."""
        q_v, q_w = self.weight / config.v_max**2, self.turn_weight / config.w_max**2
        return pull_weights(config.horizon, q_v, q_w, self.tail)


class ShieldSolver:
    """The solver of one robot's shield problem, in :data:`controllers.dmpc.Solver`'s form.

    Bound to the robot's index in the env (which survives a re-forming of the V) and to the
    policy's ``(N, 3)`` array of this step's clipped policy commands, which it reads.

    Args:
        robot: The robot's index in the env.
        commands: The policy's command array (shared, rewritten every step).
        pull: ``(3 H,)`` pull weights.
        params: :func:`controllers.shield_cost.shield_parameters` of the DMPC's config.
    """

    def __init__(
        self, robot: int, commands: np.ndarray, pull: np.ndarray, params: np.ndarray
    ) -> None:
        self.robot, self.commands, self.pull, self.params = robot, commands, pull, params

    def __call__(
        self, problem: LocalProblem, config: DMPCConfig, warm_start: np.ndarray
    ) -> SolveResult:
        """Solves from the policy's command held (``warm_start``, the shifted plan, is not
        used: starting from the command makes a safe one pass unchanged)."""
        return solve_shield(problem, self.commands[self.robot], self.pull, self.params, config)


class ShieldTeam:
    """Every robot's shield: a :class:`controllers.dmpc.DMPCTeam` whose robots solve the
    shield's problem (:class:`ShieldSolver`), over the DMPC's bus and per-robot loop.

    Args:
        formation: The V and its topology.
        config: The DMPC's config (barriers, bounds, horizon, solver settings).
        solvers: One :class:`ShieldSolver` per robot of ``formation``, in its order.
        history: Messages the bus keeps per sender (the channel's delay + 2).
        inner: The team to drive (default: a new one).
    """

    def __init__(
        self,
        formation: Formation,
        config: DMPCConfig,
        solvers: list[ShieldSolver],
        history: int = 2,
        inner: DMPCTeam | None = None,
    ) -> None:
        if len(solvers) != formation.num_robots:
            raise ValueError(f"{len(solvers)} shield solvers for {formation.num_robots} robots")
        self.formation, self.config, self.history = formation, config, history
        if inner is None:
            inner = DMPCTeam(formation, config, solvers[0], history, batched=False)
        for robot, solver in zip(inner.robots, solvers, strict=True):
            robot.solver = solver
        self.inner, self.solvers = inner, list(solvers)

    def reset(self) -> None:
        self.inner.reset()

    def reformed(self, formation: Formation, where: dict[int, int]) -> ShieldTeam:
        """The shields of the robots that remain, flying ``formation`` (plans, messages and
        each robot's solver kept)."""
        inner = self.inner.reformed(formation, where)
        solvers = [None] * formation.num_robots
        for old, new in where.items():
            solvers[new] = self.solvers[old]
        return ShieldTeam(formation, self.config, solvers, self.history, inner)

    def step(self, poses, obstacles, reference, nearby=None, ages=None, moving=None, fixed=None):
        """One cycle: :meth:`controllers.dmpc.DMPCTeam.step` with the shield's solvers."""
        return self.inner.step(poses, obstacles, reference, nearby, ages, moving, fixed)


@dataclass(frozen=True)
class ShieldReport(StepReport):
    """A :class:`controllers.dmpc.StepReport` (the shield's solves) with what it filtered.

    Attributes:
        policy_commands: ``(N, 3)`` the inner policy's commands, clipped into the box.
        deviation: ``(N,)`` ``|u_shield - u|_inf`` per robot [input units].
        changed: ``(N,)`` whether each command was changed (beyond the tolerance).
        policy_time: Wall time of the inner policy's ``act`` [s].
    """

    policy_commands: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    deviation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    changed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    policy_time: float = 0.0


@dataclass
class ShieldStats(PolicyStats):
    """:class:`controllers.stats.PolicyStats` of the shield's solves, with its interventions.

    Attributes:
        commands: Robot commands filtered (robots times steps).
        changed: Of those, the commands the shield changed.
        deviation: ``|u_shield - u|_inf`` over every robot and step [input units].
        changed_deviation: The same over the changed commands only.
        policy_time: The inner policy's ``act`` time per step [s].
    """

    commands: int = 0
    changed: int = 0
    deviation: RunningStats = field(default_factory=RunningStats)
    changed_deviation: RunningStats = field(default_factory=RunningStats)
    policy_time: RunningStats = field(default_factory=RunningStats)

    def record(self, report: ShieldReport) -> None:
        super().record(report)
        changed = np.asarray(report.changed, dtype=bool)
        self.commands += int(changed.size)
        self.changed += int(changed.sum())
        self.deviation.add_many(report.deviation)
        if changed.any():
            self.changed_deviation.add_many(np.asarray(report.deviation)[changed])
        self.policy_time.add(report.policy_time)

    def summary(self) -> dict[str, float | int]:
        """The interventions and the compute since the reset: commands filtered and changed,
        the changed fraction, the mean and largest change, the shield's mean solve time per
        robot and cycle time per step [s], the inner policy's time per step [s]."""
        return {
            "commands": self.commands,
            "changed_commands": self.changed,
            "changed_fraction": self.changed / self.commands if self.commands else math.nan,
            "mean_change": self.changed_deviation.mean if self.changed else 0.0,
            "max_change": self.changed_deviation.max if self.changed else 0.0,
            "mean_solve_s": self.solve_time.mean if self.solve_time.count else math.nan,
            "mean_shield_cycle_s": self.cycle_time.mean if self.cycle_time.count else math.nan,
            "mean_policy_s": self.policy_time.mean if self.policy_time.count else math.nan,
        }


def shield_of(policy) -> dict[str, float | int] | None:
    """:meth:`ShieldStats.summary` of a shielded policy since its reset; ``None`` for any
    other policy, or before its first step."""
    stats = getattr(policy, "stats", None)
    if isinstance(stats, ShieldStats) and stats.steps:
        return stats.summary()
    return None


class ShieldedPolicy(DMPCPolicy):
    """Another policy's commands through the DMPC's safety shield (module docstring).

    :class:`controllers.policy.DMPCPolicy` (the same infos reading and checks, re-forming
    after failures, ``reset()``, ``last_report``, ``stats``) driving a :class:`ShieldTeam`;
    build it with :meth:`from_env`.

    Args:
        agents: Agent names, robot ``i`` first to last.
        team: The :class:`ShieldTeam`.
        inner: The policy whose commands are filtered (``reset()``, ``act(observations,
            infos)``).
        commands: The ``(N, 3)`` array the team's solvers read the policy's commands from.
        shield: The pull weights and the change tolerance.
        channel: Whether the env's channel can delay or lose messages (ages are read).
    """

    _name = "ShieldedPolicy"
    _stats_class = ShieldStats

    def __init__(
        self,
        agents: list[str],
        team: ShieldTeam,
        inner,
        commands: np.ndarray,
        shield: ShieldConfig | None = None,
        channel: bool = False,
    ) -> None:
        super().__init__(agents, team, channel)
        self.inner = inner
        self.shield = ShieldConfig() if shield is None else shield
        self._commands = commands
        cfg = team.config
        self._bound = np.array([cfg.v_max, cfg.v_max, cfg.w_max], dtype=np.float64)
        self._tolerance = self.shield.change_tolerance * self._bound
        self.last_report: ShieldReport | None = None

    @classmethod
    def from_env(
        cls,
        env,
        inner,
        config: DMPCConfig | None = None,
        shield: ShieldConfig | None = None,
        warm: bool = True,
    ) -> ShieldedPolicy:
        """The shield of ``inner`` on ``env``, with every check of
        :meth:`controllers.policy.DMPCPolicy.from_env` (the DMPC's model and the env agree,
        the reference is long enough); ``warm`` compiles the shield's kernel first."""
        shield = ShieldConfig() if shield is None else shield
        checked = DMPCPolicy.from_env(env, config, _unbound, warm=False)
        formation = checked.team.formation
        cfg = checked.team.config.replace(max_iterations=shield.max_iterations)
        history = getattr(env, "unwrapped", env).config.comm_delay + 2
        commands = np.zeros((len(checked.agents), 3))
        pull, params = shield.pull(cfg), shield_parameters(cfg)
        solvers = [ShieldSolver(i, commands, pull, params) for i in range(len(checked.agents))]
        if warm:
            _warm_up(cfg, pull, params)
        team = ShieldTeam(formation, cfg, solvers, history)
        return cls(checked.agents, team, inner, commands, shield, checked.channel)

    def reset(self) -> None:
        """Resets the inner policy and the shield (plans, messages, statistics)."""
        self.inner.reset()
        super().reset()

    def _policy_commands(self, actions, infos) -> None:
        """Writes the inner policy's command of every agent in ``infos`` into the shared
        array, clipped into the box; a missing or malformed one is a ``ValueError``."""
        if not isinstance(actions, dict):
            raise ValueError(
                f"{self._name}: the inner policy returned {type(actions).__name__}, not a dict "
                f"of actions"
            )
        for agent in infos:
            robot = self.index.get(agent)
            if robot is None:
                continue  # DMPCPolicy's reading names it
            if agent not in actions:
                raise ValueError(f"{self._name}: the inner policy gave no action for {agent!r}")
            try:
                command = np.asarray(actions[agent], dtype=np.float64).reshape(3)
            except (TypeError, ValueError):
                raise ValueError(
                    f"{self._name}: the inner policy's action for {agent!r} is not 3 numbers: "
                    f"{actions[agent]!r}"
                ) from None
            if not np.all(np.isfinite(command)):
                raise ValueError(
                    f"{self._name}: the inner policy's action for {agent!r} is not finite: "
                    f"{command.tolist()}"
                )
            self._commands[robot] = np.clip(command, -self._bound, self._bound)

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        """The inner policy's commands, filtered by every robot's shield.

        Raises:
            ValueError: The inner policy's action of an agent is missing, not 3 numbers or
                not finite, or the infos are malformed (:meth:`DMPCPolicy.act`).
        """
        start = time.perf_counter()
        actions = self.inner.act(observations, infos)
        policy_time = time.perf_counter() - start
        self._policy_commands(actions, infos)
        report = self._cycle(infos)
        wanted = self._commands[self.members]
        deviation = np.max(np.abs(report.commands - wanted), axis=1)
        changed = np.any(np.abs(report.commands - wanted) > self._tolerance, axis=1)
        report = ShieldReport(
            **{f.name: getattr(report, f.name) for f in dataclasses.fields(StepReport)},
            policy_commands=wanted,
            deviation=deviation,
            changed=changed,
            policy_time=policy_time,
        )
        self.last_report = report
        self.stats.record(report)
        commands = report.commands.astype(np.float32)
        return {a: commands[k] for k, a in enumerate(self.active)}


def _unbound(problem, config, warm_start):  # pragma: no cover - replaced before any solve
    """A placeholder solver for :meth:`ShieldedPolicy.from_env`'s checks: the DMPC team it
    builds there is never stepped (a custom solver also skips the compiled step's warm-up)."""
    raise RuntimeError("the shield's placeholder solver was called")


def _warm_up(config: DMPCConfig, pull: np.ndarray, params: np.ndarray) -> None:
    """Compiles (or loads from numba's cache) the shield's kernel before the control loop:
    one solve with an obstacle cell and a robot inside their barriers."""
    H = config.horizon
    other = np.zeros((1, H + 1, 3))
    other[0, :, 0] = 0.5 * (config.separation_radius + config.separation_safety_radius)
    cell = np.array([[0.0, 0.5 * (config.obstacle_radius + config.safety_radius)]])
    problem = LocalProblem(config, np.zeros(3), np.zeros((H + 1, 3)), obstacles=cell, others=other)
    solve_shield(problem, np.array([config.v_max, 0.0, 0.0]), pull, params)
