"""Times the local-problem solver backends side by side on the same representative problems.

Problems come from a short seeded closed loop: a leader tracks a curved reference past a
block of obstacle cells (so the barrier band is active) and a follower tracks its slot
behind it, exchanging predicted states; every step contributes the leader's and the
follower's local problem with the shifted previous solution as warm start, so the
benchmark sees transients, obstacle passes and steady tracking, like the controller does.

For every problem each backend runs with the paper's 5 iterations; the reference optimum is
the best of a fully converged SLSQP and a fully converged Gauss-Newton SQP. Reported: median
and p99 time per solve, median and p95 relative cost gap to that optimum, the median of one
compiled cost + gradient evaluation, and the slsqp-fd / sqp median-time ratio. The last line
of output is one JSON object with those figures.

Usage: ``python -m benchmarks.solver_backends [--problems 200] [--seed 0] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
from numba import njit

from controllers.config import DMPCConfig
from controllers.cost import (
    TERM_NAMES,
    LocalProblem,
    cost_and_grad,
    cost_and_grad_numpy,
    cost_numpy,
    rollout,
    select_obstacles,
    solve_local,
    warm_up,
)
from controllers.sqp import minimize_box, shift_warm_start

BACKENDS = (  # (name, DMPCConfig overrides)
    ("sqp", (("solver", "sqp"), ("hessian", "bfgs"))),
    ("sqp-gn", (("solver", "sqp"), ("hessian", "gauss-newton"))),
    ("sqp-bfgs-identity", (("solver", "sqp"), ("hessian", "bfgs-identity"))),
    ("slsqp", (("solver", "slsqp"),)),
    ("slsqp-fd", (("solver", "slsqp-fd"),)),
)


def reference_path(t: np.ndarray, radius: float, speed: float) -> np.ndarray:
    """Poses on a circular arc through the origin heading +x, travelled at ``speed``."""
    phi = speed * t / radius
    return np.stack((radius * np.sin(phi), radius * (1 - np.cos(phi)), phi), axis=-1)


def obstacle_block(rng: np.random.Generator, radius: float, speed: float) -> np.ndarray:
    """Unit cells of a rectangular block just outside the arc, at a random place along it."""
    pose = reference_path(np.array(rng.uniform(3.0, 8.0)), radius, speed)
    normal = np.array([np.sin(pose[2]), -np.cos(pose[2])])  # right of the path
    along = np.array([np.cos(pose[2]), np.sin(pose[2])])
    gap = rng.uniform(2.9, 3.6)
    cells = [pose[:2] + (gap + i) * normal + j * along for i in range(3) for j in range(-3, 4)]
    return np.array(cells)


def generate_problems(count: int, seed: int, config: DMPCConfig):
    """``count`` (problem, warm_start) pairs from seeded leader/follower closed loops."""
    rng = np.random.default_rng(seed)
    H, dt = config.horizon, config.dt
    offset = np.array([-2.0 * math.cos(math.pi / 4), 2.0 * math.sin(math.pi / 4)])
    exact = config.replace(solver="sqp", hessian="gauss-newton", max_iterations=30)
    problems = []
    while len(problems) < count:
        radius, speed = rng.uniform(6.0, 15.0), rng.uniform(0.5, 0.9)
        cells = obstacle_block(rng, radius, speed)
        lead = reference_path(np.array(0.0), radius, speed) + rng.normal(0, [0.3, 0.3, 0.1])
        slot = reference_path(np.array(0.0), radius, speed)
        foll = np.r_[slot[:2] + _rot(slot[2]) @ offset, slot[2]] + rng.normal(0, [0.4, 0.4, 0.1])
        V_lead = np.zeros((H, 3))
        V_foll = np.zeros((H, 3))
        for step in range(40):
            ref = reference_path(dt * (step + np.arange(H + 1)), radius, speed)
            noisy = lead + rng.normal(0, [0.01, 0.01, math.radians(0.1)])
            p_lead = LocalProblem(
                config, noisy, ref, obstacles=select_obstacles(cells, noisy, config)
            )
            w_lead = shift_warm_start(V_lead)
            V_lead = solve_local(p_lead, exact, w_lead).x
            pred = rollout(noisy, V_lead, dt)
            noisy_f = foll + rng.normal(0, [0.01, 0.01, math.radians(0.1)])
            p_foll = LocalProblem(
                config,
                noisy_f,
                pred,
                offset,
                True,
                pred[None],
                np.array([2.0]),
                select_obstacles(cells, noisy_f, config),
            )
            w_foll = shift_warm_start(V_foll)
            V_foll = solve_local(p_foll, exact, w_foll).x
            problems += [(p_lead, w_lead), (p_foll, w_foll)]
            lead = rollout(lead, V_lead[:1], dt)[1]
            foll = rollout(foll, V_foll[:1], dt)[1]
    return problems[:count]


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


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
    count, V, z0, target, track, neighbours, distance, obstacles, params, grad, terms, hess
):
    total = 0.0
    for k in range(count):
        V[0] = 1e-3 * (k % 7)  # keep the compiler from hoisting the call out of the loop
        total += cost_and_grad(
            V, z0, target, track, neighbours, distance, obstacles, params, True, grad, terms, hess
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
    parser.add_argument("--problems", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5, help="timed solves per problem")
    args = parser.parse_args()

    config = DMPCConfig()
    warm_up(config)
    problems = generate_problems(args.problems, args.seed, config)
    for _name, overrides in BACKENDS:  # warm SciPy and numba on every path
        solve_local(problems[0][0], config.replace(**dict(overrides)), problems[0][1])
    optimum = np.array([converged_cost(p, w, config) for p, w in problems])

    figures: dict[str, float | int] = {"problems": len(problems)}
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
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
