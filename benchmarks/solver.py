"""The DMPC solver: backends side by side on recorded problems, and the cycle time vs N.

1. A closed-loop DMPC run on the paper scenario records every robot's local problem with
   its warm start (the shifted previous solution); a sample spread evenly over the run is
   solved by every backend with the paper's 5 iterations. The reference optimum is the best
   of a fully converged SLSQP and a fully converged Gauss-Newton SQP. Reported: median and
   p99 time per solve, median and p95 relative cost gap to that optimum, one compiled cost +
   gradient evaluation, and the slsqp-fd / sqp median-time ratio (goals: >= 150x at a median
   gap < 0.1 %).
2. The full DMPC cycle (all robots, one control step, messaging included) on the ``open``
   scenario, whose map grows with the formation, for N = 5, 11, 51, 201 (goals: linear in N,
   201 robots inside one 0.1 s control period).

The last line of output is one JSON object with every figure.

Usage: ``python benchmarks/solver.py [--problems 300] [--seed 0] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from numba import njit

import vform_env
from baselines.evaluate import record_episode
from controllers.config import DMPCConfig
from controllers.cost import TERM_NAMES, cost_and_grad, cost_and_grad_numpy, cost_numpy
from controllers.local import solve_local, warm_up
from controllers.policy import DMPCPolicy
from controllers.problem import LocalProblem
from controllers.sqp import minimize_box

BACKENDS = (  # (name, DMPCConfig overrides)
    ("sqp", (("solver", "sqp"), ("hessian", "bfgs"))),
    ("sqp-gn", (("solver", "sqp"), ("hessian", "gauss-newton"))),
    ("sqp-bfgs-identity", (("solver", "sqp"), ("hessian", "bfgs-identity"))),
    ("slsqp", (("solver", "slsqp"),)),
    ("slsqp-fd", (("solver", "slsqp-fd"),)),
)


def record_paper_problems(count: int, seed: int, config: DMPCConfig):
    """Local problems of a closed-loop DMPC run on the paper scenario, with their warm starts.

    Every robot's problem at every step is captured through the team's solver hook; ``count``
    of them, evenly spread over the run, are returned.
    """
    captured = []

    def recording_solver(problem, cfg, warm):
        captured.append((problem, np.array(warm, dtype=float)))
        return solve_local(problem, cfg, warm)

    env = vform_env.parallel_env("paper")
    policy = DMPCPolicy.from_env(env, config, solver=recording_solver)
    record_episode(env, policy, seed=seed)
    pick = np.linspace(0, len(captured) - 1, min(count, len(captured))).astype(int)
    return [captured[k] for k in pick], len(captured)


def cycle_scaling(sizes: tuple[int, ...], steps: int, config: DMPCConfig) -> dict[str, float]:
    """Median DMPC cycle time (all robots, one control step) on ``open`` for each N."""
    out = {}
    for n in sizes:
        env = vform_env.parallel_env("open", num_robots=n, noise=True)
        policy = DMPCPolicy.from_env(env, config)
        observations, infos = env.reset(seed=0)
        policy.reset()
        for _ in range(steps):
            observations, *_, infos = env.step(policy.act(observations, infos))
        cycles = np.array(policy.stats.cycle_time[5:])  # the first steps start from rest
        out[f"cycle_ms_n{n}"] = round(1e3 * float(np.median(cycles)), 3)
        out[f"cycle_us_per_robot_n{n}"] = round(1e6 * float(np.median(cycles)) / n, 2)
        print(
            f"N = {n:4d}: DMPC cycle median {1e3 * np.median(cycles):8.2f} ms "
            f"({1e6 * np.median(cycles) / n:6.1f} us per robot)"
        )
    return out


def converged_cost(problem: LocalProblem, warm: np.ndarray, config: DMPCConfig) -> float:
    """Best paper cost of a fully converged SLSQP and a fully converged Gauss-Newton SQP."""
    lower, upper = config.bounds()
    grad, terms, no_hess = np.empty(3 * config.horizon), np.empty(len(TERM_NAMES)), np.empty((0, 0))
    args = problem.arrays()

    def fun(v):
        f = cost_and_grad(np.ascontiguousarray(v), *args, True, grad, terms, no_hess)
        return f, grad.copy()

    tight = minimize_box(
        fun, warm, lower, upper, method="slsqp", max_iterations=500, slsqp_ftol=1e-14
    )
    gn = solve_local(
        problem,
        config.replace(
            hessian="gauss-newton",
            max_iterations=200,
            optimality_tolerance=1e-9,
            step_tolerance=1e-12,
        ),
        warm,
    )
    paper = cost_and_grad(np.ascontiguousarray(tight.x.ravel()), *args, False, grad, terms, no_hess)
    return min(paper, gn.cost)


@njit
def _evaluate_many(
    count, V, z0, target, track, neighbours, distance, obstacles, others, params, grad, terms, hess
):
    total = 0.0
    for k in range(count):
        V[0] = 1e-3 * (k % 7)  # keep the compiler from hoisting the call out of the loop
        total += cost_and_grad(
            V,
            z0,
            target,
            track,
            neighbours,
            distance,
            obstacles,
            others,
            params,
            True,
            grad,
            terms,
            hess,
        )
    return total


def time_cost_eval(problems, repeats: int = 20000) -> tuple[float, float]:
    """Median seconds of one compiled cost + gradient evaluation over ``problems``: called
    from compiled code (what the SQP pays) and from Python (what SciPy pays)."""
    in_jit, from_python = [], []
    for problem, warm in problems:
        V = np.ascontiguousarray(warm.ravel())
        grad, terms, no_hess = np.empty_like(V), np.empty(len(TERM_NAMES)), np.empty((0, 0))
        args = problem.arrays()
        _evaluate_many(1, V, *args, grad, terms, no_hess)
        start = time.perf_counter()
        _evaluate_many(repeats, V, *args, grad, terms, no_hess)
        in_jit.append((time.perf_counter() - start) / repeats)
        start = time.perf_counter()
        for _ in range(repeats // 10):
            cost_and_grad(V, *args, True, grad, terms, no_hess)
        from_python.append((time.perf_counter() - start) / (repeats // 10))
    return float(np.median(in_jit)), float(np.median(from_python))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5, help="timed solves per problem")
    parser.add_argument("--sizes", default="5,11,51,201", help="team sizes for the cycle time")
    parser.add_argument("--cycle-steps", type=int, default=40)
    args = parser.parse_args()

    config = DMPCConfig()
    warm_up(config)
    problems, recorded = record_paper_problems(args.problems, args.seed, config)
    print(f"{recorded} local problems recorded on the paper run; timing {len(problems)}")
    for _name, overrides in BACKENDS:  # warm SciPy and numba on every path
        solve_local(problems[0][0], config.replace(**dict(overrides)), problems[0][1])
    optimum = np.array([converged_cost(p, w, config) for p, w in problems])

    figures: dict[str, float | int] = {"problems": len(problems), "recorded": recorded}
    medians = {}
    for name, overrides in BACKENDS:
        cfg = config.replace(**dict(overrides))
        repeats = args.repeats if cfg.solver == "sqp" else max(1, args.repeats // 5)
        times, gaps, iterations = [], [], []
        for (problem, warm), best in zip(problems, optimum, strict=True):
            runs = [solve_local(problem, cfg, warm) for _ in range(repeats)]
            times.append(min(r.time_s for r in runs))
            gaps.append((runs[0].cost - best) / max(abs(best), 1e-12))
            iterations.append(runs[0].iterations)
        times, gaps, iterations = np.array(times), np.array(gaps), np.array(iterations)
        if np.any(iterations == cfg.max_iterations):
            full = times[iterations == cfg.max_iterations]
            figures[f"{name}_median_us_full_5_iterations"] = round(1e6 * float(np.median(full)), 2)
        figures[f"{name}_mean_iterations"] = round(float(np.mean(iterations)), 2)
        medians[name] = float(np.median(times))
        figures[f"{name}_median_us"] = round(1e6 * medians[name], 2)
        figures[f"{name}_p99_us"] = round(1e6 * float(np.percentile(times, 99)), 2)
        figures[f"{name}_median_gap_pct"] = round(100 * float(np.median(gaps)), 5)
        figures[f"{name}_p95_gap_pct"] = round(100 * float(np.percentile(gaps, 95)), 5)
        print(
            f"{name:17s} median {1e6 * medians[name]:9.1f} us  "
            f"p99 {figures[f'{name}_p99_us']:9.1f} us  "
            f"gap median {figures[f'{name}_median_gap_pct']:.4f} %  "
            f"p95 {figures[f'{name}_p95_gap_pct']:.4f} %"
        )

    numpy_times = []
    for problem, warm in problems[:20]:  # the paper's recipe on a plain numpy cost
        lower, upper = config.bounds()
        result = minimize_box(
            lambda v, p=problem: cost_and_grad_numpy(v, p)[:2],
            warm,
            lower,
            upper,
            method="slsqp-fd",
            max_iterations=5,
            value=lambda v, p=problem: cost_numpy(v, p)[0],
        )
        numpy_times.append(result.time_s)
    figures["slsqp-fd_numpy_cost_median_ms"] = round(1e3 * float(np.median(numpy_times)), 3)
    sqp_cfg = config.replace(solver="sqp")
    start = time.perf_counter()
    for problem, warm in problems:  # what a caller pays, Python glue included
        solve_local(problem, sqp_cfg, warm)
    figures["sqp_solve_local_call_us"] = round(
        1e6 * (time.perf_counter() - start) / len(problems), 2
    )
    in_jit, from_python = time_cost_eval(problems[:: max(1, len(problems) // 20)])
    figures["cost_grad_us"] = round(1e6 * in_jit, 3)
    figures["cost_grad_python_call_us"] = round(1e6 * from_python, 3)
    figures["ratio_slsqp_fd_over_sqp"] = round(medians["slsqp-fd"] / medians["sqp"], 1)
    figures["ratio_slsqp_fd_numpy_over_sqp"] = round(
        float(np.median(numpy_times)) / medians["sqp"], 1
    )
    sizes = tuple(int(n) for n in args.sizes.split(","))
    figures.update(cycle_scaling(sizes, args.cycle_steps, config))
    largest, smallest = max(sizes), min(sizes)
    per_robot = (
        figures[f"cycle_us_per_robot_n{largest}"] / figures[f"cycle_us_per_robot_n{smallest}"]
    )
    figures["per_robot_cycle_ratio_largest_over_smallest"] = round(per_robot, 3)
    figures[f"n{largest}_within_control_period"] = figures[f"cycle_ms_n{largest}"] < 100.0
    figures["goal_ratio_150x_met"] = figures["ratio_slsqp_fd_over_sqp"] >= 150.0
    figures["goal_gap_below_0.1pct_met"] = figures["sqp_median_gap_pct"] < 0.1
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
