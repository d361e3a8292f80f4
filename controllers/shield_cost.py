"""The safety shield's local cost ``J_s(V)`` and its solve: the DMPC's cost with the
tracking replaced by a pull toward the policy's command (:mod:`controllers.shield`).

``J_s(V) = sum_h sum_k pull[h,k] (V[h,k] - u[k])^2 + sum_{h=1..H} (obstacle barrier +
separation barrier)(z[h])`` with ``z`` the Euler rollout of ``V`` from the measured pose,
``u`` the policy's command (held over the horizon) and ``pull`` the per-variable weights
:func:`pull_weights` builds. The barriers are the DMPC's own, term for term: the kernel
*is* :func:`controllers.cost.cost_and_grad`, called with the formation term off
(``track=False``), no consensus neighbours and the effort and terminal weights zeroed in
its parameter vector (:func:`shield_parameters`), plus the pull added on top. The DMPC's
kernel is not touched, so its arithmetic on the DMPC's path is unchanged; the shield pays
a few multiplications by zero per stage.

Two implementations agree to rounding: :func:`shield_cost_numpy` (the numpy reference
:func:`controllers.cost.cost_and_grad_numpy` on the same zeroed config, plus the pull) and
the compiled :func:`shield_cost_and_grad`; :func:`solve_shield` runs the project's box SQP
(:mod:`controllers.sqp`, reverse communication) on it in one compiled call.
"""

from __future__ import annotations

import time
from types import MappingProxyType

import numpy as np
from numba import njit

from controllers.config import PARAM_NAMES, DMPCConfig
from controllers.cost import TERM_NAMES, cost_and_grad, cost_and_grad_numpy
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
    sqp_continue,
    sqp_start,
    sqp_summary,
    sqp_views,
    sqp_workspace,
)

__all__ = [
    "SHIELD_TERM_NAMES",
    "ZEROED",
    "pull_weights",
    "shield_config",
    "shield_cost_and_grad",
    "shield_cost_numpy",
    "shield_parameters",
    "solve_shield",
]

SHIELD_TERM_NAMES = ("pull", "obstacle", "separation")
"""The shield's cost terms, in the order :func:`shield_cost_and_grad` reports them."""

ZEROED = (
    "formation_weight",
    "formation_heading_weight",
    "consensus_distance_weight",
    "consensus_heading_weight",
    "effort_weight",
    "effort_turn_weight",
    "terminal_weight_x",
    "terminal_weight_y",
    "terminal_weight_theta",
)
"""The DMPC's cost parameters the shield sets to zero: every tracking, consensus, effort and
terminal weight (the formation term is also switched off by ``track=False``)."""

_ZEROED_INDEX = np.array([PARAM_NAMES.index(name) for name in ZEROED], dtype=np.int64)
_OBSTACLE, _SEPARATION = TERM_NAMES.index("obstacle"), TERM_NAMES.index("separation")
_HESSIAN_MODES = MappingProxyType(
    {"bfgs": HESSIAN_BFGS_FROM_MODEL, "gauss-newton": HESSIAN_MODEL, "bfgs-identity": HESSIAN_BFGS}
)


def shield_parameters(config: DMPCConfig) -> np.ndarray:
    """The DMPC's packed cost parameters (:meth:`DMPCConfig.cost_parameters`) with the
    :data:`ZEROED` weights set to zero: barrier, separation and ``dt`` as the DMPC's."""
    params = config.cost_parameters()
    params[_ZEROED_INDEX] = 0.0
    return params


def shield_config(config: DMPCConfig) -> DMPCConfig:
    """``config`` with the :data:`ZEROED` weights at zero, for the numpy reference (which
    reads fields, not the packed vector); lengths and barrier weights as they are."""
    zero = {
        name: 0.0
        for name in ZEROED
        if not name.startswith("terminal_weight_") and name != "effort_turn_weight"
    }
    # Through dataclasses' replace with length_scale 1: fields already scaled stay as they
    # are instead of being scaled again where they happen to equal a default.
    fields = {**config.to_dict(), **zero, "length_scale": 1.0}
    fields.update(effort_turn_weight=0.0, terminal_weight=(0.0, 0.0, 0.0))
    return DMPCConfig(**fields)


def pull_weights(horizon: int, weight: float, turn_weight: float, tail: float) -> np.ndarray:
    """``(3 H,)`` pull weights: ``(weight, weight, turn_weight)`` on the first command,
    ``tail`` times that on every later one."""
    stage = np.array([weight, weight, turn_weight], dtype=np.float64)
    scale = np.full(horizon, float(tail))
    scale[0] = 1.0
    return np.ascontiguousarray((scale[:, None] * stage[None, :]).ravel())


def shield_cost_numpy(
    V: np.ndarray,
    problem: LocalProblem,
    command: np.ndarray,
    pull: np.ndarray,
    smooth: bool = True,
) -> tuple[float, np.ndarray, dict[str, float]]:
    """Reference ``(total, grad (3 H,), terms)`` of the shield's cost, ``terms`` keyed by
    :data:`SHIELD_TERM_NAMES`.

    Args:
        V: ``(H, 3)`` or ``(3 H,)`` commands.
        problem: The robot's local problem; only its pose, obstacles, others and config
            are read (its config is zeroed by :func:`shield_config`).
        command: ``(3,)`` the policy's command ``u``.
        pull: ``(3 H,)`` weights (:func:`pull_weights`).
        smooth: The solver's barrier merit (default) or the paper's barrier.
    """
    V = np.asarray(V, dtype=np.float64).reshape(-1)
    H = problem.config.horizon
    zeroed = LocalProblem(
        shield_config(problem.config),
        problem.z0,
        np.zeros((H + 1, 3)),
        track=False,
        obstacles=problem.obstacles,
        others=problem.others,
        others_radius=problem.others_radius,
    )
    _, grad, terms = cost_and_grad_numpy(V, zeroed, smooth)
    error = V - np.tile(np.asarray(command, dtype=np.float64), H)
    out = {
        "pull": float(np.sum(pull * error**2)),
        "obstacle": terms["obstacle"],
        "separation": terms["separation"],
    }
    return sum(out.values()), grad + 2.0 * pull * error, out


@njit(cache=True, error_model="numpy")
def shield_cost_and_grad(
    V, reference, pull, z0, obstacles, others, others_radius, params, smooth, grad, terms, hess
):
    """Compiled shield cost, gradient and optionally the Gauss-Newton Hessian model.

    Args:
        V: ``(3 H,)`` commands.
        reference: ``(3 H,)`` the policy's command held over the horizon.
        pull: ``(3 H,)`` pull weights.
        z0, obstacles, others, others_radius: As in :class:`LocalProblem`.
        params: :func:`shield_parameters` of the DMPC's config.
        smooth: The solver's barrier merit (see :func:`controllers.cost.barrier`).
        grad: ``(3 H,)`` output gradient.
        terms: ``(3,)`` output, the terms in :data:`SHIELD_TERM_NAMES` order.
        hess: ``(3 H, 3 H)`` output for the Hessian model (the barriers' Gauss-Newton
            model plus the pull's exact ``2 diag(pull)``), or an empty ``(0, 0)`` array.

    Returns:
        The total cost.
    """
    n = V.size
    H = n // 3
    target = np.zeros((H + 1, 3))
    no_neighbours = np.zeros((0, H + 1, 3))
    no_distance = np.zeros(0)
    dmpc_terms = np.empty(len(TERM_NAMES))
    barriers = cost_and_grad(
        V,
        z0,
        target,
        False,
        no_neighbours,
        no_distance,
        obstacles,
        others,
        others_radius,
        params,
        smooth,
        grad,
        dmpc_terms,
        hess,
    )
    total_pull = 0.0
    for k in range(n):
        e = V[k] - reference[k]
        total_pull += pull[k] * e * e
        grad[k] += 2.0 * pull[k] * e
    if hess.shape[0] > 0:
        for k in range(n):
            hess[k, k] += 2.0 * pull[k]
    terms[0] = total_pull
    terms[1] = dmpc_terms[_OBSTACLE]
    terms[2] = dmpc_terms[_SEPARATION]
    return barriers + total_pull


@njit(cache=True, error_model="numpy")
def _solve_shield_sqp(
    x0,
    lower,
    upper,
    max_iterations,
    opt_tol,
    step_tol,
    hessian_mode,
    reference,
    pull,
    z0,
    obstacles,
    others,
    others_radius,
    params,
    x_out,
):
    """The shield's solve: the SQP on the smooth merit. Returns ``(cost, iterations,
    status_code)`` with ``cost`` the merit at the solution written to ``x_out``."""
    n = x0.size
    w, iw = sqp_workspace(n)
    x, _, xt, gt, B = sqp_views(w, n)
    terms = np.empty(len(SHIELD_TERM_NAMES))
    no_hess = np.empty((0, 0))
    scratch = np.empty(n)
    request = sqp_start(w, iw, x0, lower, upper, max_iterations, opt_tol, step_tol, hessian_mode)
    while request != REQUEST_DONE:
        point = xt if request == REQUEST_VALUE_GRADIENT else x
        grad_out = gt if request == REQUEST_VALUE_GRADIENT else scratch
        hess_out = B if request == REQUEST_HESSIAN else no_hess
        cost = shield_cost_and_grad(
            point,
            reference,
            pull,
            z0,
            obstacles,
            others,
            others_radius,
            params,
            True,
            grad_out,
            terms,
            hess_out,
        )
        request = sqp_continue(w, iw, cost if request == REQUEST_VALUE_GRADIENT else 0.0)
    x_out[:] = x
    cost, iterations, status, _ = sqp_summary(w, iw)
    return cost, iterations, status


def solve_shield(
    problem: LocalProblem,
    command: np.ndarray,
    pull: np.ndarray,
    params: np.ndarray | None = None,
    config: DMPCConfig | None = None,
) -> SolveResult:
    """Solves the shield's problem of one robot, started from ``command`` held over the
    horizon (so a command the barriers do not touch comes back unchanged, 0 iterations).

    Args:
        problem: The robot's local problem (pose, obstacles, others; tracking data unused).
        command: ``(3,)`` the policy's command, inside the bounds.
        pull: ``(3 H,)`` pull weights (:func:`pull_weights`).
        params: :func:`shield_parameters` of ``problem.config`` (computed when omitted).
        config: Solver settings (bounds, ``hessian``, iterations, tolerances); defaults to
            ``problem.config``. The shield always runs the compiled SQP, whatever
            ``config.solver`` says.

    Returns:
        A :class:`SolveResult` with ``x`` of shape ``(H, 3)``, ``cost`` the smooth merit.
    """
    cfg = problem.config if config is None else config
    H = problem.config.horizon
    lower, upper = cfg._bounds_cache
    params = shield_parameters(problem.config) if params is None else params
    reference = np.tile(np.asarray(command, dtype=np.float64).reshape(3), H)
    x = np.empty(3 * H)
    start = time.perf_counter()
    cost, iterations, code = _solve_shield_sqp(
        reference.copy(),
        lower,
        upper,
        cfg.max_iterations,
        cfg.optimality_tolerance,
        cfg.step_tolerance,
        _HESSIAN_MODES[cfg.hessian],
        reference,
        np.ascontiguousarray(pull, dtype=np.float64),
        problem.z0,
        problem.obstacles,
        problem.others,
        problem.others_radius,
        params,
        x,
    )
    elapsed = time.perf_counter() - start
    status = STATUS_NAMES[code]
    return SolveResult(x.reshape(H, 3), cost, iterations, status, elapsed, status != "error")
