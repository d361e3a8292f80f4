"""The linear algebra of one SQP iteration: the damped BFGS update and the exact box QP.

Knows nothing of robots or of the SQP loop (:mod:`controllers.sqp`): small dense kernels,
compiled with numba, for problems of a few dozen variables.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["box_qp", "damped_bfgs_update"]


@njit(cache=True, error_model="numpy")
def damped_bfgs_update(B, s, y, first):
    """Powell-damped BFGS update; keeps B positive definite even when s'y <= 0."""
    n = s.size
    sy = 0.0
    yy = 0.0
    for i in range(n):
        sy += s[i] * y[i]
        yy += y[i] * y[i]
    if first and sy > 0.0:
        # Shanno-Phua scaling of the identity start (Nocedal & Wright eq. 6.20): the raw
        # identity is off by orders of magnitude for penalty-weighted costs.
        scale = yy / sy
        for i in range(n):
            for j in range(n):
                B[i, j] = scale if i == j else 0.0
    Bs = np.empty(n)
    sBs = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += B[i, j] * s[j]
        Bs[i] = acc
        sBs += s[i] * acc
    if not sBs > 1e-300:
        return
    theta = 1.0
    if sy < 0.2 * sBs:
        theta = 0.8 * sBs / (sBs - sy)
    r = np.empty(n)
    sr = 0.0
    for i in range(n):
        r[i] = theta * y[i] + (1.0 - theta) * Bs[i]
        sr += s[i] * r[i]
    if not sr > 1e-300:
        return
    for i in range(n):
        for j in range(n):
            B[i, j] += r[i] * r[j] / sr - Bs[i] * Bs[j] / sBs


@njit(cache=True, error_model="numpy")
def box_qp(B, g, lo, hi, d, state, free, chol, rhs):
    """Exact solution of ``min g'd + d'Bd/2`` s.t. ``lo <= d <= hi`` (B SPD, lo <= 0 <= hi).

    Primal active-set method started from the feasible point ``d = 0``: solve the
    equality-constrained QP on the free variables, walk towards it until a bound blocks
    (fix that variable), and once the free solution is feasible release the bound with the
    most negative multiplier. Finite for SPD ``B``; capped at ``4 n + 10`` passes as a guard
    against degenerate cycling.

    Args:
        B: ``(n, n)`` symmetric positive-definite model Hessian.
        g: ``(n,)`` model gradient.
        lo, hi: ``(n,)`` step bounds.
        d: ``(n,)`` output step.
        state, free: ``(n,)`` int64 work arrays (bound state, free-variable list).
        chol: ``(n, n)`` float work array.
        rhs: ``(n,)`` float work array.

    Returns:
        The number of passes, or -1 if the guard stopped it (``d`` is then feasible but
        possibly not optimal).
    """
    n = g.size
    for i in range(n):
        d[i] = 0.0
        if hi[i] - lo[i] <= 0.0:
            state[i] = 2  # degenerate box: fixed for good
            d[i] = lo[i]
        elif lo[i] >= 0.0 and g[i] > 0.0:
            state[i] = -1
        elif hi[i] <= 0.0 and g[i] < 0.0:
            state[i] = 1
        else:
            state[i] = 0
    for it in range(4 * n + 10):
        nf = 0
        for i in range(n):
            if state[i] == 0:
                free[nf] = i
                nf += 1
        if nf > 0:
            for a in range(nf):
                i = free[a]
                acc = -g[i]
                for j in range(n):
                    if state[j] != 0:
                        acc -= B[i, j] * d[j]
                rhs[a] = acc
            _cholesky_solve(B, free, nf, chol, rhs)
            alpha = 1.0
            block = -1
            side = 0
            for a in range(nf):
                i = free[a]
                t = rhs[a]
                if t < lo[i] and t < d[i]:
                    cand = (lo[i] - d[i]) / (t - d[i])
                    if cand < alpha:
                        alpha, block, side = cand, i, -1
                elif t > hi[i] and t > d[i]:
                    cand = (hi[i] - d[i]) / (t - d[i])
                    if cand < alpha:
                        alpha, block, side = cand, i, 1
            alpha = max(alpha, 0.0)
            for a in range(nf):
                i = free[a]
                d[i] += alpha * (rhs[a] - d[i])
            if block >= 0:
                d[block] = lo[block] if side < 0 else hi[block]
                state[block] = side
                continue
        worst = 0.0
        release = -1
        for i in range(n):
            if state[i] == -1 or state[i] == 1:
                q = g[i]
                for j in range(n):
                    q += B[i, j] * d[j]
                violation = -q if state[i] == -1 else q
                if violation > worst + 1e-12 * (1.0 + abs(g[i])):
                    worst = violation
                    release = i
        if release < 0:
            for i in range(n):
                d[i] = min(max(d[i], lo[i]), hi[i])
            return it + 1
        state[release] = 0
    for i in range(n):
        d[i] = min(max(d[i], lo[i]), hi[i])
    return -1


@njit(cache=True, error_model="numpy")
def _cholesky_solve(B, idx, m, L, rhs):
    """Solves ``B[idx, idx] z = rhs[:m]`` in place by Cholesky; tiny pivots are floored so a
    numerically semi-definite model still gives a (large but finite) step."""
    for a in range(m):
        for b in range(a + 1):
            acc = B[idx[a], idx[b]]
            for k in range(b):
                acc -= L[a, k] * L[b, k]
            if a == b:
                floor = 1e-12 * (1.0 + abs(B[idx[a], idx[a]]))
                L[a, a] = math.sqrt(max(acc, floor))
            else:
                L[a, b] = acc / L[b, b]
    for a in range(m):
        acc = rhs[a]
        for k in range(a):
            acc -= L[a, k] * rhs[k]
        rhs[a] = acc / L[a, a]
    for a in range(m - 1, -1, -1):
        acc = rhs[a]
        for k in range(a + 1, m):
            acc -= L[k, a] * rhs[k]
        rhs[a] = acc / L[a, a]
