"""Centralised MPC (``cmpc``): one joint problem over every robot's inputs, the yardstick.

Each control step one solver — on a central computer that sees every robot's measured
pose, its obstacle cells, its range sensor's nearby robots and the moving obstacles it
senses — builds every robot's local problem exactly as the DMPC robot would
(:meth:`controllers.dmpc.RobotController.problem`: the same cost terms, weights, cell
selection, fixed others), but instead of taking its virtual leader's, neighbours' and
nearby robots' predicted states from messages, it decides all ``3 H N`` inputs at once
with every pairwise term evaluated on the joint rollout
(:class:`controllers.joint_cost.JointProblem`). It runs the project's box SQP
(:func:`controllers.sqp.minimize_box`) with the DMPC's solver options (backend, Hessian
model, iterations, tolerances, bounds), on the compiled joint cost and its exact gradient
(:func:`controllers.joint_kernel.joint_cost_and_grad`), the BFGS started from the joint
Gauss-Newton model (:func:`controllers.joint_kernel.joint_gauss_newton_kernel`, compiled from
:func:`controllers.joint_cost.joint_gauss_newton`), warm-started
from the previous joint plan shifted.

What it does not model: communication. It assumes an ideal link from every robot to the
centre and back (poses up, commands down, no delay or loss), whatever the env's channel
does to the robot-to-robot links (the env models those only). Its traffic is counted as
the ``2 (N - 1)`` messages of a centre on the leader. A failed joint solve falls back, for
every robot, to the previous joint plan shifted (while one is left), then to a stop.
"""

from __future__ import annotations

import time

import numpy as np

from controllers.config import DMPCConfig
from controllers.dmpc import RobotController, StepReport, shift_horizon
from controllers.joint_cost import JointProblem, joint_rollout
from controllers.joint_kernel import joint_arrays, joint_cost_and_grad, joint_gauss_newton_kernel
from controllers.sqp import SolveResult, minimize_box
from vform_model.formation import Formation

__all__ = ["CentralTeam", "check_separation", "solve_joint", "warm_up_joint"]


def check_separation(formation: Formation, config: DMPCConfig) -> None:
    """The DMPC team's check: the separation barrier must not reach into the V's slots."""
    offsets = np.asarray(formation.offsets)
    gaps = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1)
    closest = gaps[np.triu_indices(len(offsets), 1)].min(initial=np.inf)
    if config.separation_weight > 0 and closest <= config.separation_safety_radius:
        raise ValueError(
            f"separation_safety_radius={config.separation_safety_radius} must stay below the "
            f"formation's closest desired distance ({closest:.3f}): the barrier would push "
            f"robots out of their slots"
        )


def solve_joint(
    problem: JointProblem, warm_start: np.ndarray | None = None
) -> tuple[SolveResult, np.ndarray]:
    """Solves the joint problem with the DMPC's solver settings (``problem.config``).

    Args:
        problem: The joint problem.
        warm_start: ``(N, H, 3)`` initial commands (zeros when omitted), clipped into the
            bounds.

    Returns:
        ``(result, terms)``: a :class:`SolveResult` with ``x`` of shape ``(N, H, 3)`` and
        ``cost`` the paper's joint cost (``smooth=False``) at ``x``, and ``terms`` ``(N,
        6)`` every robot's local terms there.
    """
    cfg = problem.config
    N, H = problem.num_robots, cfg.horizon
    lower, upper = (np.tile(bound, N) for bound in cfg._bounds_cache)
    x0 = np.zeros((N, H, 3)) if warm_start is None else np.asarray(warm_start, dtype=float)
    if x0.shape != (N, H, 3):
        raise ValueError(f"warm_start must have shape ({N}, {H}, 3), got {x0.shape}")
    args = joint_arrays(problem)
    grad, terms = np.empty(3 * H * N), np.empty((N, 6))
    smooth = cfg.solver != "slsqp-fd"  # slsqp-fd is the paper's recipe: the paper's cost

    def fun(x):
        f = joint_cost_and_grad(np.ascontiguousarray(x), *args, smooth, grad, terms)
        return f, grad.copy()

    def value(x):
        return joint_cost_and_grad(np.ascontiguousarray(x), *args, False, grad, terms)

    model = np.empty((3 * H * N, 3 * H * N))

    def gauss_newton(x):
        joint_gauss_newton_kernel(np.ascontiguousarray(x), *args, model)
        return model

    hessian = None if cfg.hessian == "bfgs-identity" else gauss_newton
    result = minimize_box(
        fun,
        x0,
        lower,
        upper,
        method=cfg.solver,
        hessian=hessian,
        hessian_update="bfgs" if cfg.hessian == "bfgs" else "model",
        value=value,
        max_iterations=cfg.max_iterations,
        optimality_tolerance=cfg.optimality_tolerance,
        step_tolerance=cfg.step_tolerance,
    )
    x = np.ascontiguousarray(result.x, dtype=float).reshape(N, H, 3)
    cost = value(x.ravel()) if np.all(np.isfinite(x)) else float("nan")
    solved = SolveResult(
        x, float(cost), result.iterations, result.status, result.time_s, result.success
    )
    return solved, terms.copy()


def warm_up_joint(config: DMPCConfig | None = None) -> None:
    """Compiles (or loads from numba's cache) the joint kernel before the control loop."""
    cfg = DMPCConfig() if config is None else config
    H = cfg.horizon
    problem = JointProblem(
        cfg,
        np.zeros((2, 3)),
        np.array([-1, 0]),
        np.zeros((2, H + 1, 3)),
        np.zeros((2, 2)),
        np.ones(2, dtype=bool),
        np.array([[1, 0]]),
        np.ones(1),
        np.full((2, 1, 2), 3.0),
        np.array([[0, 1]]),
        np.zeros(1, dtype=np.int64),
        np.ones((1, H + 1, 3)),
        np.zeros(1),
    )
    for smooth in (False, True):
        joint_cost_and_grad(
            np.zeros(6 * H), *joint_arrays(problem), smooth, np.empty(6 * H), np.empty((2, 6))
        )
    joint_gauss_newton_kernel(np.zeros(6 * H), *joint_arrays(problem), np.empty((6 * H, 6 * H)))


class CentralTeam:
    """The centralised MPC of a V: one joint problem per step.

    Same interface as the distributed teams (``step``, ``reset``, ``reformed``), so the
    env-facing :class:`controllers.architectures.ArchitecturePolicy` drives it alike.

    Args:
        formation: The V (the topology gives each robot's anchor and consensus
            neighbours; no message travels on it).
        config: Cost and solver settings shared by every robot.
    """

    def __init__(self, formation: Formation, config: DMPCConfig | None = None) -> None:
        self.formation = formation
        self.config = DMPCConfig() if config is None else config
        check_separation(formation, self.config)
        self.robots = [
            RobotController(i, formation, self.config) for i in range(formation.num_robots)
        ]
        self.plan: np.ndarray | None = None
        self.plan_age = 0
        self.step_count = 0

    def reset(self) -> None:
        self.plan, self.plan_age, self.step_count = None, 0, 0

    def reformed(self, formation: Formation, where: dict[int, int]) -> CentralTeam:
        """The team of the robots that remain (``where``: old index -> new), plans kept."""
        team = CentralTeam(formation, self.config)
        if self.plan is not None:
            plan = np.zeros((formation.num_robots, self.config.horizon, 3))
            for old, new in where.items():
                plan[new] = self.plan[old]
            team.plan, team.plan_age = plan, self.plan_age
        team.step_count = self.step_count
        return team

    def traffic(self, solve_time: np.ndarray) -> tuple[int, int, int, float]:
        """``(messages, rounds, phases, latency)`` of a step: a centre on the leader gathers
        ``N - 1`` poses and scatters ``N - 1`` commands (two rounds) around one solve."""
        n = self.formation.num_robots
        return 2 * (n - 1), 2, 1, float(np.nanmax(solve_time, initial=0.0))

    def problem(
        self,
        poses: np.ndarray,
        obstacles: list[np.ndarray],
        reference: np.ndarray,
        nearby: list[list[int]] | None = None,
        moving: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
        fixed: list[list[np.ndarray]] | None = None,
    ) -> JointProblem:
        """This step's joint problem (arguments as :meth:`controllers.dmpc.DMPCTeam.step`)."""
        cfg, H = self.config, self.config.horizon
        if len(reference) < H + 1:
            raise ValueError(f"reference has {len(reference)} poses, the horizon needs {H + 1}")
        horizon_steps = np.arange(H + 1) * cfg.dt
        problems, parents, consensus, separation = [], [], [], []
        for i, robot in enumerate(self.robots):
            pose = np.asarray(poses[i], dtype=float)
            # Placeholders where messages would be: the joint rollout replaces them.
            anchor = (
                np.asarray(reference[: H + 1], dtype=float)
                if robot.parent < 0
                else np.tile(poses[robot.parent], (H + 1, 1))
            )
            neighbour_states = [np.tile(poses[j], (H + 1, 1)) for j in robot.neighbours]
            others, others_radius = [], []
            for held in () if fixed is None else fixed[i]:
                others.append(np.tile(held, (H + 1, 1)))
                others_radius.append(0.0)
            if moving is not None:
                for centre, velocity, radius in zip(*moving[i], strict=True):
                    predicted = np.zeros((H + 1, 3))
                    predicted[:, :2] = centre + horizon_steps[:, None] * velocity
                    others.append(predicted)
                    others_radius.append(float(radius) - cfg.robot_radius + cfg.moving_margin)
            problems.append(
                robot.problem(pose, anchor, neighbour_states, obstacles[i], others, others_radius)
            )
            parents.append(robot.parent)
            consensus.append(robot.neighbours)
            separation.append([] if nearby is None else list(nearby[i]))
        return JointProblem.from_local(problems, parents, consensus, separation)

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
        """One control cycle (``ages`` is ignored: the centre's links are ideal)."""
        start = time.perf_counter()
        cfg, n, H = self.config, self.formation.num_robots, self.config.horizon
        problem = self.problem(poses, obstacles, reference, nearby, moving, fixed)
        warm = None if self.plan is None else np.stack([shift_horizon(p) for p in self.plan])
        try:
            result, terms = solve_joint(problem, warm)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            fallback = np.zeros((n, H, 3)) if warm is None else warm
            result = SolveResult(fallback, float("nan"), 0, f"error: {exc}", 0.0, False)
            terms = np.full((n, 6), np.nan)
        if result.success and np.all(np.isfinite(result.x)):
            self.plan, self.plan_age, outcome = result.x, 0, "solved"
        elif self.plan is not None and self.plan_age + 1 < H:
            self.plan, self.plan_age, outcome = warm, self.plan_age + 1, "shifted"
        else:
            self.plan, self.plan_age, outcome = None, 0, "stopped"
        plan = np.zeros((n, H, 3)) if self.plan is None else self.plan
        predictions = joint_rollout(problem.z0, plan, cfg.dt)
        self.step_count += 1
        return StepReport(
            plan[:, 0].copy(),
            predictions,
            np.full(n, result.time_s),
            np.full(n, result.iterations, dtype=np.int64),
            (result.status,) * n,
            (outcome,) * n,
            terms.sum(axis=1),
            time.perf_counter() - start,
        )
