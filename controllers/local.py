"""Solving one robot's local problem: the compiled SQP loop and the SciPy backends.

:func:`solve_local` is what the DMPC layer calls every step; :func:`warm_up` compiles (or
loads from numba's cache) every kernel before the control loop starts.
"""

from __future__ import annotations

import math
import time
from types import MappingProxyType

import numpy as np
from numba import njit

from controllers.config import PARAM_NAMES, DMPCConfig
from controllers.cost import TERM_NAMES, cost_and_grad
from controllers.problem import LocalProblem
from controllers.sqp import (
    HESSIAN_BFGS,
    HESSIAN_BFGS_FROM_MODEL,
    HESSIAN_MODEL,
    REQUEST_DONE,
    REQUEST_HESSIAN,
    REQUEST_VALUE_GRADIENT,
    STATUS_NAMES,
    SolveResult,
    minimize_box,
    sqp_continue,
    sqp_start,
    sqp_summary,
    sqp_views,
    sqp_workspace,
)

__all__ = ["solve_local", "warm_up"]

_DT, _RSAFE = PARAM_NAMES.index("dt"), PARAM_NAMES.index("safety_radius")
_HESSIAN_MODES = MappingProxyType(
    {"bfgs": HESSIAN_BFGS_FROM_MODEL, "gauss-newton": HESSIAN_MODEL, "bfgs-identity": HESSIAN_BFGS}
)


@njit(cache=True, error_model="numpy")
def _reachable_obstacles(obstacles, z0, lower, upper, p):
    """The cells some feasible command sequence can bring within ``r_safe``: dropping the
    others is exact for every iterate, and most of the ``r_filter`` disc is out of reach."""
    H = lower.size // 3
    reach = 0.0
    for h in range(H):
        vx = max(abs(lower[3 * h]), abs(upper[3 * h]))
        vy = max(abs(lower[3 * h + 1]), abs(upper[3 * h + 1]))
        reach += p[_DT] * math.sqrt(vx * vx + vy * vy)
    limit = (p[_RSAFE] + reach) * (1.0 + 1e-9)
    keep = np.empty(obstacles.shape[0], dtype=np.int64)
    count = 0
    for m in range(obstacles.shape[0]):
        dx, dy = obstacles[m, 0] - z0[0], obstacles[m, 1] - z0[1]
        if dx * dx + dy * dy < limit * limit:
            keep[count] = m
            count += 1
    out = np.empty((count, 2))
    for k in range(count):
        out[k, 0], out[k, 1] = obstacles[keep[k], 0], obstacles[keep[k], 1]
    return out


@njit(cache=True, error_model="numpy")
def _solve_sqp(
    x0,
    lower,
    upper,
    max_iterations,
    opt_tol,
    step_tol,
    hessian_mode,
    z0,
    target,
    track,
    neighbours,
    neighbour_distance,
    all_obstacles,
    others,
    others_radius,
    params,
    x_out,
):
    """The compiled solve of one local problem: SQP on the smooth merit, paper cost at the
    end. Returns ``(paper_cost, iterations, status_code)``."""
    n = x0.size
    obstacles = _reachable_obstacles(all_obstacles, z0, lower, upper, params)
    w, iw = sqp_workspace(n)
    x, _, xt, gt, B = sqp_views(w, n)
    terms = np.empty(len(TERM_NAMES))
    no_hess = np.empty((0, 0))
    scratch = np.empty(n)
    request = sqp_start(w, iw, x0, lower, upper, max_iterations, opt_tol, step_tol, hessian_mode)
    cost = 0.0
    while True:
        # One call site for the cost kernel (see sqp_continue); the final pass evaluates
        # the paper's cost at the solution.
        done = request == REQUEST_DONE
        if done:
            x_out[:] = x
        point = x_out if done else (xt if request == REQUEST_VALUE_GRADIENT else x)
        grad_out = gt if request == REQUEST_VALUE_GRADIENT else scratch
        hess_out = B if request == REQUEST_HESSIAN else no_hess
        cost = cost_and_grad(
            point,
            z0,
            target,
            track,
            neighbours,
            neighbour_distance,
            obstacles,
            others,
            others_radius,
            params,
            not done,
            grad_out,
            terms,
            hess_out,
        )
        if done:
            break
        request = sqp_continue(w, iw, cost if request == REQUEST_VALUE_GRADIENT else 0.0)
    _, iterations, status, _ = sqp_summary(w, iw)
    return cost, iterations, status


def solve_local(
    problem: LocalProblem,
    config: DMPCConfig | None = None,
    warm_start: np.ndarray | None = None,
) -> SolveResult:
    """Solves one robot's local problem; what the DMPC layer calls every step.

    Args:
        problem: The local problem (its ``config`` supplies the cost parameters).
        config: Solver settings (``solver``, ``hessian``, iterations, tolerances, bounds);
            defaults to ``problem.config``.
        warm_start: ``(H, 3)`` initial commands, e.g. the previous solution shifted by
            :func:`controllers.dmpc.shift_horizon`;
            zeros when omitted. Clipped into the bounds; a non-finite one gives an
            ``"error"`` result (``success`` False) rather than an exception.

    Returns:
        A :class:`SolveResult` with ``x`` of shape ``(H, 3)`` and ``cost`` the paper's cost
        (``smooth=False``) at ``x``.
    """
    cfg = problem.config if config is None else config
    H = problem.config.horizon
    if cfg.horizon != H:
        raise ValueError(f"config.horizon={cfg.horizon} differs from the problem's H={H}")
    lower, upper = cfg._bounds_cache
    if warm_start is None:
        x0 = np.zeros(3 * H)
    else:
        x0 = np.ascontiguousarray(warm_start, dtype=np.float64).reshape(-1)
        if x0.size != 3 * H:
            raise ValueError(f"warm_start must have shape ({H}, 3), got {np.shape(warm_start)}")
    args = problem.arrays()
    if cfg.solver == "sqp":
        # The kernel clips x0 and reports a non-finite one as "error"; checking here in numpy
        # would cost more than the solve.
        x = np.empty(3 * H)
        start = time.perf_counter()
        cost, iterations, code = _solve_sqp(
            x0,
            lower,
            upper,
            cfg.max_iterations,
            cfg.optimality_tolerance,
            cfg.step_tolerance,
            _HESSIAN_MODES[cfg.hessian],
            *args,
            x,
        )
        elapsed = time.perf_counter() - start
        status = STATUS_NAMES[code]
        return SolveResult(x.reshape(H, 3), cost, iterations, status, elapsed, status != "error")
    if not np.all(np.isfinite(x0)):
        return SolveResult(
            np.clip(np.nan_to_num(x0), lower, upper).reshape(H, 3), math.nan, 0, "error", 0.0, False
        )
    x0 = np.clip(x0, lower, upper)

    grad, terms, no_hess = np.empty(3 * H), np.empty(len(TERM_NAMES)), np.empty((0, 0))
    smooth = cfg.solver == "slsqp"  # slsqp-fd is the paper's recipe: the paper's cost

    def fun(v):
        f = cost_and_grad(np.ascontiguousarray(v), *args, smooth, grad, terms, no_hess)
        return f, grad.copy()

    def value(v):
        return cost_and_grad(np.ascontiguousarray(v), *args, False, grad, terms, no_hess)

    result = minimize_box(
        fun,
        x0.reshape(H, 3),
        lower,
        upper,
        method=cfg.solver,
        value=value,
        max_iterations=cfg.max_iterations,
    )
    cost = value(result.x.ravel())
    return SolveResult(
        result.x, float(cost), result.iterations, result.status, result.time_s, result.success
    )


def warm_up(config: DMPCConfig | None = None) -> None:
    """Compiles (or loads from numba's cache) every kernel so the control loop never does."""
    cfg = DMPCConfig() if config is None else config
    H = cfg.horizon
    anchor = np.zeros((H + 1, 3))
    anchor[:, 0] = np.linspace(0.0, 0.5, H + 1)
    problem = LocalProblem(
        cfg,
        np.zeros(3),
        anchor,
        np.array([-1.0, 1.0]),
        True,
        np.zeros((1, H + 1, 3)),
        np.ones(1),
        np.array([[0.0, 3.0]]),
    )
    for hessian in ("bfgs", "gauss-newton"):
        solve_local(problem, cfg.replace(solver="sqp", hessian=hessian))
    cost_and_grad(
        np.zeros(3 * H),
        *problem.arrays(),
        False,
        np.empty(3 * H),
        np.empty(len(TERM_NAMES)),
        np.empty((0, 0)),
    )
