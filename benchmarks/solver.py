"""The DMPC solver: backends side by side on recorded problems, and the cycle time vs N.

1. A closed-loop DMPC run on the paper scenario records every robot's local problem with
   its warm start (the shifted previous solution); a sample spread evenly over the run is
   solved by every backend with the paper's 5 iterations. The reference optimum is the best
   of a fully converged SLSQP and a fully converged Gauss-Newton SQP. Every contender is
   timed by the one helper :func:`time_solves`: the same number of solves of each problem,
   backends interleaved problem by problem (so a load spike hits them alike), the median
   per problem, then the median and p99 over problems. Two clocks are kept: the backend's
   own (``SolveResult.time_s``, the iterations only) and the caller's (the whole call, set-up
   and Python glue included). Reported: both, the median and p95 relative cost gap to that
   optimum, one compiled cost + gradient evaluation, and the median-time ratios of SciPy
   SLSQP with the same analytic gradient (``slsqp``) and with finite differences
   (``slsqp-fd``, the paper's recipe) over ours (goals: >= 150x over ``slsqp-fd`` at a
   median gap < 0.1 %).
2. The full DMPC cycle (all robots, one control step, messaging included) on the ``open``
   scenario, whose map grows with the formation, for N = 5, 51, 201, 1001: the compiled
   team step (``batched``, :mod:`controllers.batch`), the same on two threads
   (``parallel``) and the per-robot Python loop it replaced (``loop``, the "before"), all on
   the same infos in the same run, with the whole policy call (``act``: reading the infos
   too) and the env step beside them (goals: 201 robots < 5 ms, 1,001 robots < 50 ms,
   linear in N). ``--cycle-only`` runs only this part.

The last line of output is one JSON object with every figure, the machine and its load
average around the cycle runs (the figures move with what else the machine is running).

Usage: ``python benchmarks/solver.py [--problems 300] [--seed 0] [--repeats 5]
[--sizes 5,51,201,1001] [--cycle-steps 40] [--variants batched,loop,parallel] [--cycle-only]
[--quick]``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
from numba import njit

import vform_env
from controllers import infos as infos_module
from controllers.config import DMPCConfig
from controllers.cost import TERM_NAMES, cost_and_grad, cost_and_grad_numpy, cost_numpy
from controllers.dmpc import DMPCTeam
from controllers.local import solve_local, warm_up
from controllers.policy import DMPCPolicy
from controllers.problem import LocalProblem
from controllers.sqp import SolveResult, minimize_box
from vform_eval.rollout import record_episode

from _common import emit, parse_args, require_at_least

BACKENDS = (  # (name, DMPCConfig overrides)
    ("sqp", (("solver", "sqp"), ("hessian", "bfgs"))),
    ("sqp-gn", (("solver", "sqp"), ("hessian", "gauss-newton"))),
    ("sqp-bfgs-identity", (("solver", "sqp"), ("hessian", "bfgs-identity"))),
    ("slsqp", (("solver", "slsqp"),)),
    ("slsqp-fd", (("solver", "slsqp-fd"),)),
)
NUMPY_RECIPE = "slsqp-fd-numpy"  # the paper's recipe on a plain numpy cost
NUMPY_PROBLEMS = 20  # it is slow: timed on this many of the problems


def team_sizes(text: str) -> list[int]:
    """``--sizes``: comma-separated robot counts, e.g. ``5,11,51``."""
    try:
        return [int(n) for n in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 5,11,51, got {text!r}") from None


# How the cycle runs: one compiled call on one thread (the default), the same on two threads,
# and the per-robot Python loop it replaced (the "before").
CYCLE_VARIANTS = ("batched", "loop", "parallel")


def cycle_variants(text: str) -> list[str]:
    """``--variants``: comma-separated names from :data:`CYCLE_VARIANTS`."""
    names = text.split(",")
    unknown = [v for v in names if v not in CYCLE_VARIANTS]
    if unknown or len(set(names)) != len(names) or "batched" not in names:
        raise argparse.ArgumentTypeError(
            f"expected distinct names from {','.join(CYCLE_VARIANTS)}, batched among them, "
            f"got {text!r}"
        )
    return names


# The parallel variant is left out of --quick: its kernel is compiled on first use (~1 min).
QUICK = {
    "problems": 12,
    "repeats": 2,
    "sizes": "5,11",
    "cycle_steps": 12,
    "eval_repeats": 2000,
    "variants": "batched,loop",
}
GOALS_MS = {201: 5.0, 1001: 50.0}  # issue 14: the DMPC cycle at 201 and 1,001 robots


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


def _variant_policy(env, config: DMPCConfig, variant: str) -> DMPCPolicy:
    """A DMPC policy for ``env`` whose team runs ``variant``: ``batched`` (the default: one
    compiled call per cycle, one thread), ``parallel`` (the same, the V's branches on two
    threads), ``loop`` (the per-robot Python loop the batched step replaced: the "before")."""
    policy = DMPCPolicy.from_env(env, config)
    team = policy.team
    if variant != "batched":
        team = DMPCTeam(team.formation, team.config, history=team.bus._history)
        team.batched, team.parallel = variant != "loop", variant == "parallel"
        policy = DMPCPolicy(list(env.possible_agents), team, policy.channel)
    return policy


def _drive(n: int, config: DMPCConfig, variants: list[str], steps: int):
    """One ``open`` run of ``steps`` with ``n`` robots, every variant acting on the same
    infos; returns per variant the cycle and ``act`` times, and the env step times."""
    env = vform_env.parallel_env("open", num_robots=n, noise=True)
    policies = {v: _variant_policy(env, config, v) for v in variants}
    observations, infos = env.reset(seed=0)
    for policy in policies.values():
        policy.reset()
    cycle = {v: [] for v in variants}
    act = {v: [] for v in variants}
    env_step = []
    stack_from = infos_module.STACK_FROM
    for step in range(steps):
        actions = None
        for k in range(len(variants)):
            variant = variants[(step + k) % len(variants)]
            # The "before" reads the infos robot by robot too, as it did.
            infos_module.STACK_FROM = 10**9 if variant == "loop" else stack_from
            start = time.perf_counter()
            commands = policies[variant].act(observations, infos)
            act[variant].append(time.perf_counter() - start)
            infos_module.STACK_FROM = stack_from
            cycle[variant].append(policies[variant].last_report.cycle_time)
            actions = commands if variant == variants[0] else actions
        start = time.perf_counter()
        observations, *_, infos = env.step(actions)
        env_step.append(time.perf_counter() - start)
    return cycle, act, env_step


def cycle_scaling(
    sizes: tuple[int, ...], steps: int, config: DMPCConfig, variants: tuple[str, ...]
) -> dict[str, float]:
    """Median DMPC cycle time (all robots, one control step) on ``open`` for each N, for
    every variant, and the env step and ``act`` beside it.

    ``batched`` and ``loop`` act on the same infos each step (the first one's commands
    drive the env; both give the same commands, so their teams stay in step), in an order
    that rotates every step so that a load spike hits them alike. ``parallel`` gets a run
    of its own on the same seed (the same trajectory): its worker threads spin for a while
    after each cycle and would slow whatever ran next. The first 5 steps (from rest,
    kernels loading) are not counted. ``act`` is the whole policy call: reading the infos
    (robot by robot for ``loop``, as before; stacked from
    :data:`controllers.infos.STACK_FROM` robots on otherwise), the cycle, the commands.
    """
    out = {}
    shared = [v for v in variants if v != "parallel"]
    for n in sizes:
        cycle, act, env_step = _drive(n, config, shared, steps) if shared else ({}, {}, [])
        if "parallel" in variants:
            alone = _drive(n, config, ["parallel"], steps)
            cycle.update(alone[0])
            act.update(alone[1])
            env_step = env_step or alone[2]

        def median(values):
            return float(np.median(values[5:]))

        line = [f"N = {n:4d}:"]
        for variant in variants:
            key = "" if variant == "batched" else f"{variant}_"
            c = median(cycle[variant])
            out[f"{key}cycle_ms_n{n}"] = round(1e3 * c, 3)
            out[f"{key}cycle_us_per_robot_n{n}"] = round(1e6 * c / n, 2)
            out[f"{key}act_ms_n{n}"] = round(1e3 * median(act[variant]), 3)
            line.append(f"{variant} {1e3 * c:7.2f} ms ({1e6 * c / n:5.1f} us/robot)")
        out[f"env_step_ms_n{n}"] = round(1e3 * median(env_step), 3)
        if "loop" in variants and "batched" in variants:
            out[f"speedup_over_loop_n{n}"] = round(
                out[f"loop_cycle_ms_n{n}"] / out[f"cycle_ms_n{n}"], 1
            )
        acts = ", ".join(
            f"{v} {out[('' if v == 'batched' else v + '_') + f'act_ms_n{n}']:.2f}" for v in variants
        )
        line.append(f"act {acts} ms; env step {out[f'env_step_ms_n{n}']:.2f} ms")
        print("  ".join(line), flush=True)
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
    count,
    V,
    z0,
    target,
    track,
    neighbours,
    distance,
    obstacles,
    others,
    others_radius,
    params,
    grad,
    terms,
    hess,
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
            others_radius,
            params,
            True,
            grad,
            terms,
            hess,
        )
    return total


def time_solves(solve: Callable[[], SolveResult], repeats: int) -> tuple[float, float, SolveResult]:
    """Calls ``solve`` ``repeats`` times: the one way every contender is timed.

    Returns the median of the backend's own clock (``time_s``), the median wall time of the
    whole call, and the first result (its cost and iterations; every run is the same
    deterministic solve).
    """
    own, call, first = [], [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = solve()
        call.append(time.perf_counter() - start)
        own.append(result.time_s)
        first = result if first is None else first
    return float(np.median(own)), float(np.median(call)), first


def numpy_recipe(problem: LocalProblem, warm: np.ndarray, config: DMPCConfig) -> SolveResult:
    """The paper's recipe end to end in Python: SLSQP, finite differences, a numpy cost."""
    lower, upper = config.bounds()
    return minimize_box(
        lambda v: cost_and_grad_numpy(v, problem)[:2],
        warm,
        lower,
        upper,
        method="slsqp-fd",
        max_iterations=config.max_iterations,
        value=lambda v: cost_numpy(v, problem)[0],
    )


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


def time_backends(problems, optimum, config: DMPCConfig, repeats: int) -> dict[str, dict]:
    """Every contender on every problem, interleaved, each through :func:`time_solves`.

    Returns per contender the arrays ``own``, ``call`` (seconds, per problem), ``gap``
    (relative to ``optimum``; NaN for the numpy recipe, which has its own cost code),
    ``iterations`` and ``problems`` (the indices timed).
    """
    configs = {name: config.replace(**dict(overrides)) for name, overrides in BACKENDS}
    rows: dict[str, dict[str, list]] = {
        name: {"own": [], "call": [], "gap": [], "iterations": [], "problems": []}
        for name in (*configs, NUMPY_RECIPE)
    }
    numpy_every = max(1, len(problems) // NUMPY_PROBLEMS)
    for k, ((problem, warm), best) in enumerate(zip(problems, optimum, strict=True)):
        contenders = {
            name: (lambda p=problem, c=cfg, w=warm: solve_local(p, c, w))
            for name, cfg in configs.items()
        }
        if k % numpy_every == 0:
            contenders[NUMPY_RECIPE] = lambda p=problem, w=warm: numpy_recipe(p, w, config)
        for name, solve in contenders.items():
            own, call, result = time_solves(solve, repeats)
            row = rows[name]
            row["own"].append(own)
            row["call"].append(call)
            relative = (result.cost - best) / max(abs(best), 1e-12)
            row["gap"].append(relative if name != NUMPY_RECIPE else np.nan)
            row["iterations"].append(result.iterations)
            row["problems"].append(k)
    return {name: {key: np.array(v) for key, v in row.items()} for name, row in rows.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5, help="timed solves per problem")
    parser.add_argument(
        "--sizes", type=team_sizes, default="5,51,201,1001", help="team sizes for the cycle time"
    )
    parser.add_argument("--cycle-steps", type=int, default=40)
    parser.add_argument(
        "--variants",
        type=cycle_variants,
        default=",".join(CYCLE_VARIANTS),
        help=f"cycle variants to time side by side, from {','.join(CYCLE_VARIANTS)} (the "
        "first drives the env)",
    )
    parser.add_argument(
        "--cycle-only", action="store_true", help="only the cycle scaling table (part 2)"
    )
    parser.add_argument(
        "--eval-repeats", type=int, default=20000, help="cost + gradient calls per problem"
    )
    args = parse_args(parser, QUICK, argv)
    # The first 5 cycles of a run are not counted; the Python-call timing uses repeats / 10.
    require_at_least(
        parser,
        args,
        {"--problems": 1, "--repeats": 1, "--cycle-steps": 6, "--eval-repeats": 10, "--sizes": 2},
    )
    sizes = tuple(args.sizes)

    config = DMPCConfig()
    warm_up(config)
    figures: dict[str, float | int | str | bool] = {"quick": args.quick}
    if not args.cycle_only:
        figures.update(solver_figures(args, config))
    figures["load_average_1min_before_cycles"] = round(os.getloadavg()[0], 2)
    figures["cycle_statistic"] = "median over steps 6.. of each run, variants on the same infos"
    figures.update(cycle_scaling(sizes, args.cycle_steps, config, tuple(args.variants)))
    figures["load_average_1min_after_cycles"] = round(os.getloadavg()[0], 2)
    largest, smallest = max(sizes), min(sizes)
    per_robot = (
        figures[f"cycle_us_per_robot_n{largest}"] / figures[f"cycle_us_per_robot_n{smallest}"]
    )
    figures["per_robot_cycle_ratio_largest_over_smallest"] = round(per_robot, 3)
    if len(sizes) > 2:  # linear in N: the same per-robot time at the two largest sizes
        second = sorted(sizes)[-2]
        figures[f"per_robot_cycle_ratio_n{largest}_over_n{second}"] = round(
            figures[f"cycle_us_per_robot_n{largest}"] / figures[f"cycle_us_per_robot_n{second}"], 3
        )
    figures[f"n{largest}_within_control_period"] = figures[f"cycle_ms_n{largest}"] < 100.0
    for n, goal in GOALS_MS.items():
        if n in sizes:
            figures[f"goal_n{n}_below_{goal:g}ms_met"] = figures[f"cycle_ms_n{n}"] < goal
    return emit(figures)


def solver_figures(args: argparse.Namespace, config: DMPCConfig) -> dict:
    """Part 1: every backend on recorded paper problems (see the module docstring)."""
    problems, recorded = record_paper_problems(args.problems, args.seed, config)
    print(f"{recorded} local problems recorded on the paper run; timing {len(problems)}")
    for _name, overrides in BACKENDS:  # warm SciPy and numba on every path
        solve_local(problems[0][0], config.replace(**dict(overrides)), problems[0][1])
    numpy_recipe(*problems[0], config)
    optimum = np.array([converged_cost(p, w, config) for p, w in problems])

    figures: dict[str, float | int | str | bool] = {
        "problems": len(problems),
        "recorded": recorded,
        "repeats": args.repeats,
        "statistic": "median of repeats per problem, then median / p99 over problems",
    }
    timed = time_backends(problems, optimum, config, args.repeats)
    for name, row in timed.items():
        own, call, iterations = row["own"], row["call"], row["iterations"]
        cap = config.max_iterations
        if np.any(iterations == cap):
            full = 1e6 * float(np.median(own[iterations == cap]))
            figures[f"{name}_median_us_full_{cap}_iterations"] = round(full, 2)
        figures[f"{name}_problems"] = len(own)
        figures[f"{name}_mean_iterations"] = round(float(np.mean(iterations)), 2)
        figures[f"{name}_median_us"] = round(1e6 * float(np.median(own)), 2)
        figures[f"{name}_p99_us"] = round(1e6 * float(np.percentile(own, 99)), 2)
        figures[f"{name}_call_median_us"] = round(1e6 * float(np.median(call)), 2)
        if name != NUMPY_RECIPE:
            figures[f"{name}_median_gap_pct"] = round(100 * float(np.median(row["gap"])), 5)
            figures[f"{name}_p95_gap_pct"] = round(100 * float(np.percentile(row["gap"], 95)), 5)
        print(
            f"{name:17s} median {figures[f'{name}_median_us']:9.1f} us  "
            f"p99 {figures[f'{name}_p99_us']:9.1f} us  "
            f"call {figures[f'{name}_call_median_us']:9.1f} us  "
            + (
                f"gap median {figures[f'{name}_median_gap_pct']:.4f} %  "
                f"p95 {figures[f'{name}_p95_gap_pct']:.4f} %"
                if name != NUMPY_RECIPE
                else f"({len(own)} problems)"
            )
        )

    ours = timed["sqp"]
    for name in ("slsqp", "slsqp-fd", NUMPY_RECIPE):
        # Ratios of medians over the same problems (the numpy recipe runs on a subset).
        theirs, key = timed[name], name.replace("-", "_")
        same = ours["own"][theirs["problems"]], ours["call"][theirs["problems"]]
        figures[f"ratio_{key}_over_sqp"] = round(
            float(np.median(theirs["own"]) / np.median(same[0])), 1
        )
        figures[f"ratio_{key}_over_sqp_call"] = round(
            float(np.median(theirs["call"]) / np.median(same[1])), 1
        )
    figures["slsqp-fd_numpy_cost_median_ms"] = round(
        1e3 * float(np.median(timed[NUMPY_RECIPE]["own"])), 3
    )
    figures["sqp_solve_local_call_us"] = figures["sqp_call_median_us"]
    in_jit, from_python = time_cost_eval(
        problems[:: max(1, len(problems) // 20)], args.eval_repeats
    )
    figures["cost_grad_us"] = round(1e6 * in_jit, 3)
    figures["cost_grad_python_call_us"] = round(1e6 * from_python, 3)
    figures["goal_ratio_150x_met"] = figures["ratio_slsqp_fd_over_sqp"] >= 150.0
    figures["goal_gap_below_0.1pct_met"] = figures["sqp_median_gap_pct"] < 0.1
    return figures


if __name__ == "__main__":
    main()
