"""The distributed layer: one local controller per robot, updated Gauss-Seidel by layer.

Each control step the :class:`DMPCTeam` walks the layered topology from the leader down
(:meth:`vform_model.formation.Formation.layers`). Every robot builds its local problem from

* its own measured pose,
* the predicted state sequences it *received* on the :class:`MessageBus` — its virtual
  leader's, published earlier in the same step, and (in ``"undirected"`` consensus mode)
  its children's, published in the previous step and shifted by one step,
* its local obstacle cells,
* the robots its range sensor sees nearby (measured poses, held over the horizon; or the
  received prediction when the robot is also a topology neighbour), and the moving
  obstacles it senses (predicted at constant velocity over the horizon), for the separation
  term,

solves it (:func:`controllers.local.solve_local`), applies the first command and publishes
its own predicted states. Only predicted state sequences travel on the bus, never commands.

The bus can be driven by the env's channel (delays and losses): then, for every link, the
env says how old the latest message that reached the receiver is (``ages``), and the
receiver reads exactly that message from the bus, propagated by its age (shifted that many
steps). A follower whose virtual leader has been silent longer than ``silence_timeout``
holds where it is instead of tracking (its barriers kept) until a fresh message arrives.

A failed solve never stops the loop: the robot falls back to its previous plan shifted by
one step (while one is left), then to a stop, and the fallback is counted.

With the default solver (:func:`solve_local`, ``solver="sqp"``) the whole cycle runs in one
compiled call (:mod:`controllers.batch`), the V's branches on separate threads; it gives the
per-robot loop's commands to the last bit. A custom solver (an injected callable, or the
SciPy backends) runs the per-robot loop below, which is also the reference the batched path
is tested against (``DMPCTeam(..., batched=False)``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controllers import batch
from controllers.bus import MessageBus, shift_horizon
from controllers.config import DMPCConfig
from controllers.cost import rollout
from controllers.local import solve_local
from controllers.packing import TeamLayout, TeamState, pack_inputs
from controllers.problem import LocalProblem, select_obstacles
from controllers.sqp import SolveResult
from vform_model.formation import Formation, FormationSpec

__all__ = ["DMPCTeam", "MessageBus", "RobotController", "StepReport", "shift_horizon"]

Solver = Callable[[LocalProblem, DMPCConfig, np.ndarray], SolveResult]


@dataclass
class RobotController:
    """Robot ``index``'s local DMPC problem and its memory between steps.

    Attributes:
        index: The robot.
        formation: The V and its topology.
        config: Cost and solver settings.
        solver: The function solving a local problem (default: :func:`solve_local`).
        state: Where :attr:`plan`, :attr:`plan_age` and :attr:`hold_point` live: the
            team's arrays (:class:`controllers.packing.TeamState`, which the compiled team
            step updates in place); one of its own when built alone.
    """

    index: int
    formation: Formation
    config: DMPCConfig
    solver: Solver = solve_local
    state: TeamState | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        f, i = self.formation, self.index
        if self.state is None:
            self.state = TeamState(f.num_robots, self.config.horizon)
        self.parent = int(f.parent[i])
        self.offset = f.relative_offset(i)
        self.neighbours = f.neighbours(i, self.config.consensus_neighbours)
        self.neighbour_distance = np.array([f.reference_distance(i, j) for j in self.neighbours])
        # Paper-literal option: robots whose parent is not the physical leader have no
        # formation term (section 3.1.1); by default every follower tracks its virtual leader.
        self.track = self.parent < 0 or not (
            self.config.second_layer_formation == "none" and self.parent != f.leader
        )

    @property
    def plan(self) -> np.ndarray | None:
        """``(H, 3)`` the commands last planned (the next warm start and the fallback), or
        ``None`` (a copy: the team's array is updated in place)."""
        i = self.index
        return self.state.plan[i].copy() if self.state.has_plan[i] else None

    @plan.setter
    def plan(self, value: np.ndarray | None) -> None:
        if value is not None:
            H = self.config.horizon
            value = np.asarray(value, dtype=np.float64)
            if value.size != 3 * H:
                raise ValueError(
                    f"robot {self.index}: a plan has shape ({H}, 3), got {value.shape}"
                )
            self.state.plan[self.index] = value.reshape(H, 3)
        self.state.has_plan[self.index] = value is not None

    @property
    def plan_age(self) -> int:
        """Steps since :attr:`plan` was solved (it is shifted once per step since)."""
        return int(self.state.plan_age[self.index])

    @plan_age.setter
    def plan_age(self, value: int) -> None:
        self.state.plan_age[self.index] = value

    @property
    def hold_point(self) -> np.ndarray | None:
        """``(3,)`` where it holds while its parent is silent (fixed when the silence
        begins, so that it does not chase its own measurement noise), ``None`` while it
        tracks."""
        i = self.index
        return self.state.hold_point[i].copy() if self.state.holding[i] else None

    @hold_point.setter
    def hold_point(self, value: np.ndarray | None) -> None:
        if value is not None:
            self.state.hold_point[self.index] = np.asarray(value, dtype=np.float64).reshape(3)
        self.state.holding[self.index] = value is not None

    def reset(self) -> None:
        self.plan, self.plan_age, self.hold_point = None, 0, None

    def problem(
        self,
        pose: np.ndarray,
        anchor: np.ndarray,
        neighbour_states: list[np.ndarray],
        obstacles: np.ndarray,
        others: list[np.ndarray] = (),
        others_radius: list[float] = (),
        hold: bool = False,
    ) -> LocalProblem:
        """This step's local problem.

        Args:
            pose: ``(3,)`` measured pose.
            anchor: ``(H + 1, 3)`` the reference (leader) or the parent's prediction.
            neighbour_states: ``(H + 1, 3)`` predictions of ``self.neighbours``, in order.
            obstacles: ``(m, 2)`` nearby obstacle-cell centres.
            others: ``(H + 1, 3)`` predicted or held poses of nearby robots and moving
                obstacles.
            others_radius: How much larger than a robot each of ``others`` is.
            hold: Hold still where the robot was when it began holding, instead of tracking
                its slot (the parent is silent).
        """
        H = self.config.horizon
        offset = self.offset
        if not hold:
            self.hold_point = None
        else:
            if self.hold_point is None:
                self.hold_point = np.asarray(pose, dtype=float).copy()
            anchor, offset = np.tile(self.hold_point, (H + 1, 1)), np.zeros(2)
        return LocalProblem(
            self.config,
            pose,
            anchor,
            offset,
            self.track or hold,
            np.array(neighbour_states).reshape(len(neighbour_states), H + 1, 3),
            self.neighbour_distance,
            select_obstacles(obstacles, pose, self.config),
            np.array(others).reshape(len(others), H + 1, 3),
            np.array(others_radius, dtype=float).reshape(len(others)),
        )

    def solve(self, problem: LocalProblem) -> tuple[np.ndarray, SolveResult, str]:
        """Solves, falling back when the solver fails.

        Returns:
            ``(plan, result, outcome)``: the ``(H, 3)`` commands to follow, the solver's
            result, and ``"solved"``, ``"shifted"`` (previous plan, shifted) or ``"stopped"``.
        """
        H = self.config.horizon
        warm = np.zeros((H, 3)) if self.plan is None else shift_horizon(self.plan)
        try:
            result = self.solver(problem, self.config, warm)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            result = SolveResult(warm, float("nan"), 0, f"error: {exc}", 0.0, False)
        if result.success and np.all(np.isfinite(result.x)):
            self.plan, self.plan_age = np.asarray(result.x, dtype=float), 0
            return self.plan, result, "solved"
        if self.plan is not None and self.plan_age + 1 < H:
            self.plan, self.plan_age = shift_horizon(self.plan), self.plan_age + 1
            return self.plan, result, "shifted"
        # No plan left: stand still, and keep stopping until a solve succeeds again.
        self.plan, self.plan_age = None, 0
        return np.zeros((H, 3)), result, "stopped"


_WARMED: set[bool] = set()


def _warm_batched(parallel: bool) -> None:
    """Loads (or compiles) the compiled team step once per process, and measures the cycle
    counter's rate, so that no timed cycle pays for either: one step of a 3-robot team."""
    if parallel in _WARMED:
        return
    _WARMED.add(parallel)  # before the team below, whose constructor comes back here
    formation = FormationSpec(3).build()
    team = DMPCTeam(formation, DMPCConfig())
    team.parallel = parallel
    H = team.config.horizon
    poses = np.column_stack((formation.offsets, np.zeros(3)))
    reference = np.tile(poses[formation.leader], (H + 1, 1))
    cells = [np.zeros((0, 2)), np.array([[1.0, 3.0]]), np.zeros((0, 2))]
    team.step(poses, cells, reference, [[1], [0, 2], [1]])


@dataclass(frozen=True)
class StepReport:
    """What one DMPC cycle did.

    Attributes:
        commands: ``(N, 3)`` commands applied.
        predictions: ``(N, H + 1, 3)`` predicted states each robot published.
        solve_time: ``(N,)`` solver wall time per robot [s] (in the compiled step: read from
            the CPU's cycle counter around each solve, see :mod:`controllers.batch`).
        iterations: ``(N,)`` SQP iterations per robot.
        status: Solver status per robot.
        outcome: ``"solved"``, ``"shifted"`` or ``"stopped"`` per robot.
        cost: ``(N,)`` the paper's local cost at each solution.
        cycle_time: Wall time of the whole cycle, all robots and messaging [s].
    """

    commands: np.ndarray
    predictions: np.ndarray
    solve_time: np.ndarray
    iterations: np.ndarray
    status: tuple[str, ...]
    outcome: tuple[str, ...]
    cost: np.ndarray
    cycle_time: float


class DMPCTeam:
    """Every robot's controller, updated layer by layer from the leader down.

    Args:
        formation: The V and its topology.
        config: Cost and solver settings shared by every robot.
        solver: Local solver (default :func:`solve_local`); injectable for tests.
        history: Messages the bus keeps per sender (the channel's delay + 2).
        batched: Run the cycle in one compiled call when the solver allows it (the default
            solver with ``solver="sqp"``); False: always the per-robot loop.

    Attributes:
        parallel: Whether the compiled cycle runs the V's branches on separate threads
            (default :data:`controllers.batch.PARALLEL`; the same commands either way).
    """

    def __init__(
        self,
        formation: Formation,
        config: DMPCConfig | None = None,
        solver: Solver = solve_local,
        history: int = 2,
        batched: bool = True,
    ) -> None:
        self.formation = formation
        self.config = DMPCConfig() if config is None else config
        offsets = np.asarray(formation.offsets, dtype=np.float64)
        closest = np.inf
        for start in range(1, len(offsets), 256):  # every pair j < i, in blocks of rows
            rows = offsets[start : start + 256]
            gap = np.hypot(*np.moveaxis(rows[:, None, :] - offsets[None, : start + 255], 2, 0))
            below = np.arange(start, start + len(rows))[:, None] > np.arange(gap.shape[1])
            closest = min(closest, float(gap[below].min()))
        if self.config.separation_weight > 0 and closest <= self.config.separation_safety_radius:
            raise ValueError(
                f"separation_safety_radius={self.config.separation_safety_radius} must stay "
                f"below the formation's closest desired distance ({closest:.3f}): the barrier "
                f"would push robots out of their slots"
            )
        self.state = TeamState(formation.num_robots, self.config.horizon)
        self.robots = [
            RobotController(i, formation, self.config, solver, self.state)
            for i in range(formation.num_robots)
        ]
        self.bus = MessageBus(
            formation, self.config.consensus_neighbours, history, self.config.horizon + 1
        )
        self.order = [robot for layer in formation.layers() for robot in layer]
        self._layout = TeamLayout.build(self.robots, self.order, self.bus)
        self.batched = bool(batched)
        self.parallel = batch.PARALLEL
        self.step_count = 0
        if self._can_batch():
            _warm_batched(self.parallel)

    def reset(self) -> None:
        self.state.reset()
        self.bus.clear()
        self.step_count = 0

    def reformed(self, formation: Formation, where: dict[int, int]) -> DMPCTeam:
        """The team of the robots that remain, flying ``formation``, without a restart.

        ``where`` maps each surviving robot's index here to its index in ``formation``;
        each keeps its plan (the next warm start), the bus keeps its messages, the step
        count goes on.
        """
        team = DMPCTeam(
            formation, self.config, self.robots[0].solver, self.bus._history, self.batched
        )
        for old, new in where.items():
            team.robots[new].plan = self.robots[old].plan
            team.robots[new].plan_age = self.robots[old].plan_age
            team.robots[new].hold_point = self.robots[old].hold_point
        team.bus = self.bus.remapped(formation, self.config.consensus_neighbours, where)
        team.step_count, team.parallel = self.step_count, self.parallel
        return team

    def _can_batch(self) -> bool:
        """Whether this cycle may run compiled: the default solver everywhere, on the sqp
        backend, with the team's own state and a bus of the team's topology."""
        cfg, bus = self.config, self.bus
        return (
            self.batched
            and cfg.solver == "sqp"
            and bus.formation is self.formation
            and bus.mode == cfg.consensus_neighbours
            and all(
                r.solver is solve_local and r.config is cfg and r.state is self.state
                for r in self.robots
            )
        )

    def step(
        self,
        poses: np.ndarray,
        obstacles: list[np.ndarray],
        reference: np.ndarray,
        nearby: list[list[int]] | None = None,
        ages: list[dict[int, int]] | None = None,
        moving: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
        fixed: list[list[np.ndarray]] | None = None,
    ) -> StepReport:
        """One control cycle.

        Args:
            poses: ``(N, 3)`` measured poses.
            obstacles: Per robot, ``(m_i, 2)`` nearby obstacle-cell centres.
            reference: ``(>= H + 1, 3)`` the leader's reference from now on.
            nearby: Per robot, the indices of the robots its sensor sees (``None``: none).
            ages: Per robot, ``{neighbour: age}`` of the latest message the channel delivered
                from each topology neighbour (``None``: perfect delivery).
            moving: Per robot, the moving obstacles it senses: positions ``(q, 2)``,
                velocities ``(q, 2)``, radii ``(q,)`` (``None``: none).
            fixed: Per robot, ``(3,)`` poses of other robots its sensor sees that are not
                in the team (failed ones), held over the horizon (``None``: none).

        The per-robot lists may also come packed (:mod:`controllers.packed`, as
        :mod:`controllers.infos` reads a large team's infos). With the default solver the
        cycle runs compiled (:mod:`controllers.batch`) unless an input is unusual (not
        finite, misshapen): then, like with a custom solver, the per-robot loop runs.

        Returns:
            The cycle's :class:`StepReport`.
        """
        start = time.perf_counter()
        cfg, n, H = self.config, self.formation.num_robots, self.config.horizon
        if len(reference) < H + 1:
            raise ValueError(f"reference has {len(reference)} poses, the horizon needs {H + 1}")
        packed = None
        if self._can_batch():
            packed = pack_inputs(self, poses, obstacles, reference, nearby, ages, moving, fixed)
        if packed is not None:
            *fields, cost = batch.run_step(self, packed)
            self.step_count += 1
            return StepReport(*fields, cost, time.perf_counter() - start)
        commands = np.zeros((n, 3))
        predictions = np.zeros((n, H + 1, 3))
        solve_time, iterations, cost = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n)
        status, outcome = [""] * n, [""] * n
        step = self.step_count
        horizon_steps = np.arange(H + 1) * cfg.dt
        for i in self.order:
            robot = self.robots[i]
            pose = np.asarray(poses[i], dtype=float)
            age = None if ages is None else ages[i]
            hold = False
            if robot.parent < 0:
                anchor = np.asarray(reference[: H + 1], dtype=float)
            else:
                parent_age = None if age is None else age.get(robot.parent, -1)
                anchor = self.bus.receive(i, robot.parent, step, parent_age)
                message = self.bus.message(i, robot.parent, step, parent_age)
                silent = step if message is None else step - message[0]
                hold = age is not None and silent > cfg.silence_timeout
            neighbour_states = []
            for j in robot.neighbours:
                states = (
                    anchor
                    if j == robot.parent
                    else self.bus.receive(i, j, step, None if age is None else age.get(j, -1))
                )
                # Before a neighbour's first message, assume it stands still.
                neighbour_states.append(np.tile(poses[j], (H + 1, 1)) if states is None else states)
            if anchor is None:  # nothing from the parent yet: hold
                anchor, hold = np.tile(pose, (H + 1, 1)), True
            others, others_radius = [], []
            for j in () if nearby is None else nearby[i]:
                states = (
                    self.bus.receive(i, j, step, None if age is None else age.get(j, -1))
                    if j in robot.neighbours
                    else None
                )
                others.append(np.tile(poses[j], (H + 1, 1)) if states is None else states)
                others_radius.append(0.0)
            for held in () if fixed is None else fixed[i]:
                others.append(np.tile(held, (H + 1, 1)))
                others_radius.append(0.0)
            if moving is not None:
                for centre, velocity, radius in zip(*moving[i], strict=True):
                    # Constant velocity over the horizon; the heading column is unused.
                    predicted = np.zeros((H + 1, 3))
                    predicted[:, :2] = centre + horizon_steps[:, None] * velocity
                    others.append(predicted)
                    others_radius.append(float(radius) - cfg.robot_radius + cfg.moving_margin)
            problem = robot.problem(
                pose, anchor, neighbour_states, obstacles[i], others, others_radius, hold
            )
            plan, result, outcome[i] = robot.solve(problem)
            predicted = rollout(pose, plan, cfg.dt)
            self.bus.publish(i, step, predicted)
            commands[i], predictions[i] = plan[0], predicted
            solve_time[i], iterations[i], status[i] = (
                result.time_s,
                result.iterations,
                result.status,
            )
            cost[i] = result.cost
        self.step_count += 1
        return StepReport(
            commands,
            predictions,
            solve_time,
            iterations,
            tuple(status),
            tuple(outcome),
            cost,
            time.perf_counter() - start,
        )
