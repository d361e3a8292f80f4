"""The distributed layer: one local controller per robot, updated Gauss-Seidel by layer.

Each control step the :class:`DMPCTeam` walks the layered topology from the leader down
(:meth:`vform_model.formation.Formation.layers`). Every robot builds its local problem from

* its own measured pose,
* the predicted state sequences it *received* on the :class:`MessageBus` — its virtual
  leader's, published earlier in the same step, and (in ``"undirected"`` consensus mode)
  its children's, published in the previous step and shifted by one step,
* its local obstacle cells,
* the robots its range sensor sees nearby (measured poses, held over the horizon; or the
  received prediction when the robot is also a topology neighbour), for the separation term,

solves it (:func:`controllers.local.solve_local`), applies the first command and publishes
its own predicted states. Only predicted state sequences travel on the bus, never commands.

A failed solve never stops the loop: the robot falls back to its previous plan shifted by
one step (while one is left), then to a stop, and the fallback is counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controllers.config import DMPCConfig
from controllers.cost import rollout
from controllers.local import solve_local
from controllers.problem import LocalProblem, select_obstacles
from controllers.sqp import SolveResult
from vform_model.formation import Formation

__all__ = ["DMPCTeam", "MessageBus", "RobotController", "StepReport", "shift_horizon"]

Solver = Callable[[LocalProblem, DMPCConfig, np.ndarray], SolveResult]


def shift_horizon(sequence: np.ndarray) -> np.ndarray:
    """A sequence over the horizon one control step later: drop the first row, repeat the last.

    The receding-horizon shift of both things a robot carries between steps: its plan
    (``(H, 3)`` commands, the next warm start and the fallback) and a received prediction
    (``(H + 1, 3)`` states, aligned to the step it is read at).

    Returns:
        A new ``(n, m)`` array ``[sequence[1], ..., sequence[n-1], sequence[n-1]]``.
    """
    sequence = np.asarray(sequence, dtype=np.float64)
    if sequence.ndim != 2 or sequence.shape[0] < 1:
        raise ValueError(f"sequence must have shape (n, m) with n >= 1, got {sequence.shape}")
    return np.concatenate((sequence[1:], sequence[-1:]), axis=0)


class MessageBus:
    """Carries predicted state sequences along the topology's directed edges.

    A robot may only read what a robot it receives from (``adjacency[i, j] = 1``, or the
    reverse edge in ``"undirected"`` mode) has published; reading anything else is an error,
    so the controllers cannot cheat on the topology. Delivery is perfect: every message
    arrives at once, none is lost.

    Args:
        formation: The topology.
        mode: ``"in"`` or ``"undirected"`` (see :meth:`Formation.neighbours`).
    """

    def __init__(self, formation: Formation, mode: str = "in") -> None:
        self._allowed = [set(formation.neighbours(i, mode)) for i in range(formation.num_robots)]
        self._latest: dict[int, tuple[int, np.ndarray]] = {}
        self.messages = 0

    def clear(self) -> None:
        self._latest.clear()
        self.messages = 0

    def publish(self, sender: int, step: int, states: np.ndarray) -> None:
        """Publishes ``sender``'s ``(H + 1, 3)`` predicted states computed at ``step``."""
        self._latest[sender] = (step, states)
        self.messages += 1

    def receive(self, receiver: int, sender: int, step: int) -> np.ndarray | None:
        """``sender``'s latest prediction aligned to ``step`` (``None`` before its first).

        A prediction published ``k`` steps earlier is shifted ``k`` times (at most
        ``len(states) - 1``: by then every row is the last one, so a sender silent for
        thousands of steps costs no more than one silent for a horizon).
        """
        if sender not in self._allowed[receiver]:
            raise ValueError(f"robot {receiver} does not receive from robot {sender}")
        if sender not in self._latest:
            return None
        published, states = self._latest[sender]
        for _ in range(min(step - published, len(states) - 1)):
            states = shift_horizon(states)
        return states


@dataclass
class RobotController:
    """Robot ``index``'s local DMPC problem and its memory between steps.

    Attributes:
        index: The robot.
        formation: The V and its topology.
        config: Cost and solver settings.
        solver: The function solving a local problem (default: :func:`solve_local`).
    """

    index: int
    formation: Formation
    config: DMPCConfig
    solver: Solver = solve_local
    plan: np.ndarray | None = field(default=None, init=False)
    plan_age: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        f, i = self.formation, self.index
        self.parent = int(f.parent[i])
        self.offset = f.relative_offset(i)
        self.neighbours = f.neighbours(i, self.config.consensus_neighbours)
        self.neighbour_distance = np.array([f.reference_distance(i, j) for j in self.neighbours])
        # Paper-literal option: robots whose parent is not the physical leader have no
        # formation term (section 3.1.1); by default every follower tracks its virtual leader.
        self.track = self.parent < 0 or not (
            self.config.second_layer_formation == "none" and self.parent != f.leader
        )

    def reset(self) -> None:
        self.plan, self.plan_age = None, 0

    def problem(
        self,
        pose: np.ndarray,
        anchor: np.ndarray,
        neighbour_states: list[np.ndarray],
        obstacles: np.ndarray,
        others: list[np.ndarray] = (),
    ) -> LocalProblem:
        """This step's local problem.

        Args:
            pose: ``(3,)`` measured pose.
            anchor: ``(H + 1, 3)`` the reference (leader) or the parent's prediction.
            neighbour_states: ``(H + 1, 3)`` predictions of ``self.neighbours``, in order.
            obstacles: ``(m, 2)`` nearby obstacle-cell centres.
            others: ``(H + 1, 3)`` predicted or held poses of nearby robots.
        """
        H = self.config.horizon
        return LocalProblem(
            self.config,
            pose,
            anchor,
            self.offset,
            self.track,
            np.array(neighbour_states).reshape(len(neighbour_states), H + 1, 3),
            self.neighbour_distance,
            select_obstacles(obstacles, pose, self.config),
            np.array(others).reshape(len(others), H + 1, 3),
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


@dataclass(frozen=True)
class StepReport:
    """What one DMPC cycle did.

    Attributes:
        commands: ``(N, 3)`` commands applied.
        predictions: ``(N, H + 1, 3)`` predicted states each robot published.
        solve_time: ``(N,)`` solver wall time per robot [s].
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
    """

    def __init__(
        self, formation: Formation, config: DMPCConfig | None = None, solver: Solver = solve_local
    ) -> None:
        self.formation = formation
        self.config = DMPCConfig() if config is None else config
        closest = min(
            (
                formation.reference_distance(i, j)
                for i in range(formation.num_robots)
                for j in range(i)
            ),
            default=np.inf,
        )
        if self.config.separation_weight > 0 and closest <= self.config.separation_safety_radius:
            raise ValueError(
                f"separation_safety_radius={self.config.separation_safety_radius} must stay "
                f"below the formation's closest desired distance ({closest:.3f}): the barrier "
                f"would push robots out of their slots"
            )
        self.robots = [
            RobotController(i, formation, self.config, solver) for i in range(formation.num_robots)
        ]
        self.bus = MessageBus(formation, self.config.consensus_neighbours)
        self.order = [robot for layer in formation.layers() for robot in layer]
        self.step_count = 0

    def reset(self) -> None:
        for robot in self.robots:
            robot.reset()
        self.bus.clear()
        self.step_count = 0

    def step(
        self,
        poses: np.ndarray,
        obstacles: list[np.ndarray],
        reference: np.ndarray,
        nearby: list[list[int]] | None = None,
    ) -> StepReport:
        """One control cycle.

        Args:
            poses: ``(N, 3)`` measured poses.
            obstacles: Per robot, ``(m_i, 2)`` nearby obstacle-cell centres.
            reference: ``(>= H + 1, 3)`` the leader's reference from now on.
            nearby: Per robot, the indices of the robots its sensor sees (``None``: none).

        Returns:
            The cycle's :class:`StepReport`.
        """
        start = time.perf_counter()
        cfg, n, H = self.config, self.formation.num_robots, self.config.horizon
        if len(reference) < H + 1:
            raise ValueError(f"reference has {len(reference)} poses, the horizon needs {H + 1}")
        commands = np.zeros((n, 3))
        predictions = np.zeros((n, H + 1, 3))
        solve_time, iterations, cost = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n)
        status, outcome = [""] * n, [""] * n
        step = self.step_count
        for i in self.order:
            robot = self.robots[i]
            pose = np.asarray(poses[i], dtype=float)
            if robot.parent < 0:
                anchor = np.asarray(reference[: H + 1], dtype=float)
            else:
                anchor = self.bus.receive(i, robot.parent, step)
            neighbour_states = []
            for j in robot.neighbours:
                states = anchor if j == robot.parent else self.bus.receive(i, j, step)
                # Before a neighbour's first message, assume it stands still.
                neighbour_states.append(np.tile(poses[j], (H + 1, 1)) if states is None else states)
            others = []
            for j in () if nearby is None else nearby[i]:
                states = self.bus.receive(i, j, step) if j in robot.neighbours else None
                others.append(np.tile(poses[j], (H + 1, 1)) if states is None else states)
            problem = robot.problem(pose, anchor, neighbour_states, obstacles[i], others)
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
