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
    so the controllers cannot cheat on the topology. Without ``age`` delivery is perfect:
    a receiver reads the latest message. With ``age`` (the env's channel) it reads the one
    the channel delivered: the latest published at or before ``step - age``.

    Args:
        formation: The topology.
        mode: ``"in"`` or ``"undirected"`` (see :meth:`Formation.neighbours`).
        history: Messages kept per sender (at least the channel's delay + 2; older ones a
            receiver has are in its own copy).
    """

    def __init__(self, formation: Formation, mode: str = "in", history: int = 2) -> None:
        self._allowed = [set(formation.neighbours(i, mode)) for i in range(formation.num_robots)]
        self._history = max(2, int(history))
        self._sent: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._held: dict[tuple[int, int], tuple[int, np.ndarray]] = {}
        self.messages = 0

    def clear(self) -> None:
        self._sent.clear()
        self._held.clear()
        self.messages = 0

    def publish(self, sender: int, step: int, states: np.ndarray) -> None:
        """Publishes ``sender``'s ``(H + 1, 3)`` predicted states computed at ``step``."""
        sent = self._sent.setdefault(sender, [])
        sent.append((step, states))
        if len(sent) > self._history:
            del sent[0]
        self.messages += 1

    def receive(
        self, receiver: int, sender: int, step: int, age: int | None = None
    ) -> np.ndarray | None:
        """``sender``'s prediction aligned to ``step`` (``None`` when there is none).

        Without ``age``, the latest one; with it, the latest published at or before
        ``step - age`` (``age < 0``: nothing has arrived). A prediction published ``k``
        steps earlier is shifted ``k`` times (at most ``len(states) - 1``: by then every row
        is the last one, so a sender silent for thousands of steps costs no more than one
        silent for a horizon).
        """
        if sender not in self._allowed[receiver]:
            raise ValueError(f"robot {receiver} does not receive from robot {sender}")
        message = self.message(receiver, sender, step, age)
        if message is None:
            return None
        published, states = message
        for _ in range(min(step - published, len(states) - 1)):
            states = shift_horizon(states)
        return states

    def remapped(self, formation: Formation, mode: str, where: dict[int, int]) -> MessageBus:
        """A bus for a re-formed team that keeps what this one carried: ``where`` maps each
        surviving robot's index here to its index there; held copies are kept for the links
        the new topology still has."""
        bus = MessageBus(formation, mode, self._history)
        for sender, sent in self._sent.items():
            if sender in where:
                bus._sent[where[sender]] = list(sent)
        for (receiver, sender), held in self._held.items():
            if receiver in where and sender in where:
                pair = (where[receiver], where[sender])
                if pair[1] in bus._allowed[pair[0]]:
                    bus._held[pair] = held
        bus.messages = self.messages
        return bus

    def message(
        self, receiver: int, sender: int, step: int, age: int | None = None
    ) -> tuple[int, np.ndarray] | None:
        """``(published step, states)`` of the message ``receiver`` holds from ``sender``."""
        sent = self._sent.get(sender, ())
        if age is None:
            return sent[-1] if sent else None
        if age < 0:
            return None
        newest = step - age
        # The latest published at or before `newest`: from the sender's recent messages, or
        # the receiver's own copy once the sender's history has moved on.
        held = self._held.get((receiver, sender))
        best = held if held is not None and held[0] <= newest else None
        for message in reversed(sent):
            if message[0] <= newest:
                if best is None or message[0] > best[0]:
                    best = message
                break
        if best is not None:
            self._held[(receiver, sender)] = best
        return best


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
    # Where it holds while its parent is silent (fixed when the silence begins, so that it
    # does not chase its own measurement noise), None while it tracks.
    hold_point: np.ndarray | None = field(default=None, init=False)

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
        self,
        formation: Formation,
        config: DMPCConfig | None = None,
        solver: Solver = solve_local,
        history: int = 2,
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
        self.bus = MessageBus(formation, self.config.consensus_neighbours, history)
        self.order = [robot for layer in formation.layers() for robot in layer]
        self.step_count = 0

    def reset(self) -> None:
        for robot in self.robots:
            robot.reset()
        self.bus.clear()
        self.step_count = 0

    def reformed(self, formation: Formation, where: dict[int, int]) -> DMPCTeam:
        """The team of the robots that remain, flying ``formation``, without a restart.

        ``where`` maps each surviving robot's index here to its index in ``formation``;
        each keeps its plan (the next warm start), the bus keeps its messages, the step
        count goes on.
        """
        team = DMPCTeam(formation, self.config, self.robots[0].solver, self.bus._history)
        for old, new in where.items():
            team.robots[new].plan = self.robots[old].plan
            team.robots[new].plan_age = self.robots[old].plan_age
            team.robots[new].hold_point = self.robots[old].hold_point
        team.bus = self.bus.remapped(formation, self.config.consensus_neighbours, where)
        team.step_count = self.step_count
        return team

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
