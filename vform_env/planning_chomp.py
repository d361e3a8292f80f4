"""CHOMP path smoothing (Zucker et al., "CHOMP: Covariant Hamiltonian optimization for
motion planning", IJRR 2013), used to smooth the leader's A* path (paper section 4.1.1).

The path is a chain of ``N`` points ``x_0 .. x_{N-1}`` spaced ``ds`` apart, both ends
fixed. The functional minimised over the interior points ``xi`` is

    U(xi)    = w_obs F_obs(xi) + F_smooth(xi),
    F_smooth = 1/2 sum_i [w_vel |x_{i+1} - x_i|^2 / ds + w_acc |x_{i+1} - 2x_i + x_{i-1}|^2 / ds^3],
    F_obs    = sum_i c(d(x_i)) |x_{i+1} - x_{i-1}| / 2        (CHOMP's arc-length weighting),

with ``d`` a signed distance field of the obstacles (bilinear between cell centres) and
CHOMP's obstacle cost

    c(d) = -d + eps/2            for d < 0,
           (eps - d)^2 / (2 eps) for 0 <= d < eps,
           0                     otherwise.

``F_smooth`` is quadratic with the banded Hessian ``A = K^T K`` (``K`` stacks the weighted
first- and second-difference matrices, end points removed). Each iteration takes the
covariant step ``xi <- xi - alpha M^{-1} grad U`` with a backtracking (Armijo) line search on
``alpha`` and the largest point displacement capped. Classic CHOMP uses ``M = A`` (one
Cholesky factor for the whole run; ``ChompConfig(obstacle_metric=False)``). By default ``M``
also carries the Gauss-Newton curvature of the obstacle term on its diagonal, still banded
(one ``solveh_banded`` per iteration, O(N)): in ``A`` alone the obstacle term is stiff in the
low-frequency modes of a long path, and the classic step needs thousands of iterations on a
200 x 200 map where this one needs about fifty. Everything runs in *cell* units, so the
parameters mean the same at every map resolution.

After the descent the result is checked point by point against the path it started from;
where clearance was lost, the obstacle weight is raised locally and the descent resumed, and
whatever is still wrong is blended back toward the start path. The clearance guarantee thus
never rests on the optimiser having converged.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve_banded, cholesky_banded, solveh_banded
from scipy.ndimage import distance_transform_edt

from vform_env.gridmap import GridMap

__all__ = ["ChompConfig", "chomp", "obstacle_distance", "resample_count"]


@dataclass(frozen=True)
class ChompConfig:
    """CHOMP parameters. Lengths are in *cells* (multiples of the map resolution).

    Attributes:
        spacing: Distance between consecutive path points before smoothing [cells].
        epsilon_margin: The obstacle cost acts up to ``eps = clearance + epsilon_margin *
            resolution`` from an occupied cell centre [cells], > 0, so ``eps > clearance``.
        obstacle_weight: ``w_obs``, weight of the obstacle functional relative to the
            smoothness functional [1].
        velocity_weight: ``w_vel``, weight of the squared first differences [1].
        acceleration_weight: ``w_acc``, weight of the squared second differences
            [cells^2]; it spreads each turn over a few cells, so curvature stays bounded.
        max_iterations: Most descent iterations.
        max_step: Largest displacement of any point in one iteration [cells]; keeps a
            step from jumping through a thin wall.
        cost_tolerance: Stop once an iteration lowers ``U`` by less than this fraction.
        step_tolerance: Stop once no point moves more than this in an iteration [cells].
        repair_width: Half-width of the window blended back toward the A* path around a
            point that lost clearance [cells].
        escalations: Re-optimisations, each with the obstacle weight multiplied by
            ``escalation_factor`` around the points that lost clearance, before blending.
        escalation_factor: That multiplier [1], >= 1.
        repair_rounds: Blending rounds before falling back to the A* path itself.
        obstacle_metric: Add the (Gauss-Newton, diagonal) curvature of the obstacle term to
            the smoothness metric ``A`` in each step. ``False`` gives classic CHOMP steps
            ``A^{-1} grad``, which for paths of hundreds of points converge far slower: the
            obstacle term is stiff in ``A``'s low-frequency modes.
    """

    spacing: float = 0.5
    epsilon_margin: float = 1.0
    obstacle_weight: float = 10.0
    velocity_weight: float = 1.0
    acceleration_weight: float = 16.0
    max_iterations: int = 400
    max_step: float = 0.25
    cost_tolerance: float = 1e-6
    step_tolerance: float = 1e-4
    repair_width: float = 3.0
    escalations: int = 2
    escalation_factor: float = 4.0
    repair_rounds: int = 20
    obstacle_metric: bool = True

    def __post_init__(self) -> None:
        for name in ("spacing", "epsilon_margin", "velocity_weight", "max_step", "repair_width"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"ChompConfig.{name} must be positive, got {value!r}")
        for name in (
            "obstacle_weight",
            "acceleration_weight",
            "cost_tolerance",
            "step_tolerance",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"ChompConfig.{name} must be >= 0, got {value!r}")
        if not np.isfinite(self.escalation_factor) or self.escalation_factor < 1:
            raise ValueError(
                f"ChompConfig.escalation_factor must be >= 1, got {self.escalation_factor!r}"
            )
        for name in ("max_iterations", "repair_rounds", "escalations"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(
                    f"ChompConfig.{name} must be a non-negative integer, got {value!r}"
                )

    def in_paper_units(self, cells_per_unit: float, **overrides) -> ChompConfig:
        """These settings read in the paper's units and converted to cells of a map with
        ``cells_per_unit`` cells per paper unit (``length_scale / resolution``), so that a
        path is smoothed on any map as on the paper's (1 cell a unit), not more sharply on a
        finer one: lengths times ``cells_per_unit``, the acceleration weight (on a squared
        length) times its square."""
        k = float(cells_per_unit)
        if k == 1.0 and not overrides:
            return self
        return dataclasses.replace(
            self,
            spacing=self.spacing * k,
            epsilon_margin=self.epsilon_margin * k,
            acceleration_weight=self.acceleration_weight * k * k,
            max_step=self.max_step * k,
            repair_width=self.repair_width * k,
            **overrides,
        )


# -- distances -------------------------------------------------------------------------------
def obstacle_distance(grid: GridMap, points: np.ndarray) -> np.ndarray:
    """Exact distance from world points to the nearest occupied cell centre.

    The same definition as :func:`vform_env.planning.inflate`, evaluated anywhere, not only at
    cell centres.

    Args:
        grid: The map.
        points: ``(..., 2)`` world points [map units].

    Returns:
        ``(...)`` distances [map units]; ``inf`` on a map without obstacles.
    """
    points = np.asarray(points, dtype=float)
    flat = points.reshape(-1, 2)
    centres, mask = grid.nearest_cells(flat, k=1)
    dist = np.where(mask[:, 0], np.hypot(*(centres[:, 0] - flat).T), np.inf)
    return dist.reshape(points.shape[:-1])


def _signed_field(occupied: np.ndarray) -> np.ndarray:
    """Signed distance field at cell centres [cells]: > 0 in free space, < 0 inside obstacles.

    At a free centre it is the distance to the nearest occupied centre (the :func:`inflate`
    definition); at an occupied centre, minus the distance to the nearest free centre, so the
    gradient points out of obstacles instead of vanishing there, and the interpolated zero
    level runs along the obstacle edges. It only steers the descent: clearance is checked
    with the exact :func:`obstacle_distance`.
    """
    outside = distance_transform_edt(~occupied)
    inside = distance_transform_edt(occupied) if (~occupied).any() else np.zeros(occupied.shape)
    return outside - inside


def _bilinear(field: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Field value and gradient at ``(P, 2)`` points in cell units (x = col, y = row)."""
    rows, cols = field.shape
    u = np.clip(z[:, 0] - 0.5, 0.0, cols - 1.0)
    v = np.clip(z[:, 1] - 0.5, 0.0, rows - 1.0)
    c0 = np.minimum(np.floor(u).astype(np.int64), max(cols - 2, 0))
    r0 = np.minimum(np.floor(v).astype(np.int64), max(rows - 2, 0))
    c1 = np.minimum(c0 + 1, cols - 1)
    r1 = np.minimum(r0 + 1, rows - 1)
    a = u - c0
    b = v - r0
    f00, f01 = field[r0, c0], field[r0, c1]
    f10, f11 = field[r1, c0], field[r1, c1]
    value = (1 - b) * ((1 - a) * f00 + a * f01) + b * ((1 - a) * f10 + a * f11)
    dx = (1 - b) * (f01 - f00) + b * (f11 - f10)
    dy = (1 - a) * (f10 - f00) + a * (f11 - f01)
    return value, np.column_stack((dx, dy))


def _obstacle_cost(d: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """CHOMP's ``c(d)`` and ``c'(d)``: linear inside obstacles, quadratic up to ``eps``."""
    cost = np.where(d < 0, -d + 0.5 * eps, np.where(d < eps, (eps - d) ** 2 / (2 * eps), 0.0))
    slope = np.where(d < 0, -1.0, np.where(d < eps, (d - eps) / eps, 0.0))
    return cost, slope


# -- resampling ------------------------------------------------------------------------------
def resample_count(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spaced along a polyline, both ends kept.

    Args:
        points: ``(K, 2)`` polyline with at least 2 distinct points.
        count: Number of output points, >= 2.

    Returns:
        ``(count, 2)`` points.
    """
    points = np.asarray(points, dtype=float)
    keep = np.concatenate(([True], np.hypot(*np.diff(points, axis=0).T) > 0.0))
    points = points[keep]
    if len(points) < 2:
        raise ValueError("polyline has fewer than 2 distinct points")
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))
    s = np.linspace(0.0, arc[-1], max(2, int(count)))
    out = np.column_stack((np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])))
    out[0], out[-1] = points[0], points[-1]
    return out


# -- the optimiser -----------------------------------------------------------------------------
def _smoothness_hessian(n: int, ds: float, w_vel: float, w_acc: float) -> np.ndarray:
    """Upper banded form (2 super-diagonals) of ``A`` for ``n`` free points."""
    a_vel = w_vel / ds
    a_acc = w_acc / ds**3
    band = np.zeros((3, n))
    band[2] = 2 * a_vel + 6 * a_acc
    band[1, 1:] = -a_vel - 4 * a_acc
    band[0, 2:] = a_acc
    # The second-difference rows touching a fixed end point contribute less to the first and
    # last free points' diagonals (K2 has no row centred on an end point).
    band[2, 0] -= a_acc
    band[2, -1] -= a_acc
    return band


class _Problem:
    """Cost and gradient of ``U`` for a chain with fixed ends, in cell units.

    ``weights`` holds ``w_obs`` per free point, so that the obstacle term can be stiffened
    locally where a first pass lost clearance.
    """

    def __init__(self, field, ends, ds, eps, config: ChompConfig, weights: np.ndarray):
        self.field = field
        self.ends = ends
        self.eps = eps
        self.weights = weights
        self.a_vel = config.velocity_weight / ds
        self.a_acc = config.acceleration_weight / ds**3

    def full(self, free: np.ndarray) -> np.ndarray:
        return np.vstack((self.ends[:1], free, self.ends[1:]))

    def cost_grad(self, free: np.ndarray, need_grad: bool = True):
        """``(U, grad U, metric diagonal)``; the last two are ``None`` without ``need_grad``."""
        z = self.full(free)
        d1 = np.diff(z, axis=0)
        d2 = z[2:] - 2 * z[1:-1] + z[:-2]
        cost = 0.5 * self.a_vel * np.sum(d1**2) + 0.5 * self.a_acc * np.sum(d2**2)
        if not self.weights.any():
            if not need_grad:
                return cost, None, None
            return cost, self._smooth_grad(z, d1, d2), np.zeros(len(free))
        d, dgrad = _bilinear(self.field, free)
        c, slope = _obstacle_cost(d, self.eps)
        chord = z[2:] - z[:-2]
        length = np.hypot(*chord.T)
        wc = self.weights * c
        cost += 0.5 * np.sum(wc * length)
        if not need_grad:
            return cost, None, None
        # Exact gradient of the discrete functional: each point's own cost gradient scaled
        # by its arc weight, plus how moving it stretches its neighbours' chords.
        tangent = chord / np.maximum(length, 1e-12)[:, None]
        g = (0.5 * self.weights * slope * length)[:, None] * dgrad
        ct = wc[:, None] * tangent
        g[1:] += 0.5 * ct[:-1]
        g[:-1] -= 0.5 * ct[1:]
        # Gauss-Newton curvature of each point's own obstacle term, made isotropic so that x
        # and y share one banded metric.
        near = (d >= 0) & (d < self.eps)
        curv = 0.5 * self.weights * length * near / self.eps * np.sum(dgrad**2, axis=1)
        return cost, self._smooth_grad(z, d1, d2) + g, curv

    def _smooth_grad(self, z, d1, d2) -> np.ndarray:
        # K^T K z restricted to the free points.
        g_vel = d1[:-1] - d1[1:]
        g_acc = np.zeros_like(z)
        g_acc[:-2] += d2
        g_acc[1:-1] -= 2 * d2
        g_acc[2:] += d2
        return self.a_vel * g_vel + self.a_acc * g_acc[1:-1]


def _descend(problem: _Problem, free: np.ndarray, band: np.ndarray, config: ChompConfig):
    """Covariant gradient descent with backtracking; returns ``(free points, iterations)``."""
    lo = np.array([0.5, 0.5])
    hi = np.array([problem.field.shape[1] - 0.5, problem.field.shape[0] - 0.5])
    cost, grad, curv = problem.cost_grad(free)
    factor = None if config.obstacle_metric else cholesky_banded(band)
    alpha = 1.0
    iterations = 0
    while iterations < config.max_iterations:
        iterations += 1
        if factor is None:
            metric = band.copy()
            metric[-1] += curv
            direction = solveh_banded(metric, grad)
        else:
            direction = cho_solve_banded((factor, False), grad)
        reach = float(np.max(np.abs(direction)))
        if reach == 0.0:
            break
        alpha = min(alpha, config.max_step / reach)
        slope = float(np.sum(grad * direction))
        accepted = False
        for _ in range(30):
            trial = np.clip(free - alpha * direction, lo, hi)
            trial_cost = problem.cost_grad(trial, need_grad=False)[0]
            if trial_cost <= cost - 1e-4 * alpha * slope:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        moved = float(np.max(np.abs(trial - free)))
        decrease = cost - trial_cost
        free = trial
        cost, grad, curv = problem.cost_grad(free)
        if decrease <= config.cost_tolerance * abs(cost) or moved <= config.step_tolerance:
            break
        alpha = min(1.0, 2.0 * alpha)
    return free, iterations


# -- clearance repair ----------------------------------------------------------------------------
def _violations(grid: GridMap, path: np.ndarray, required: np.ndarray) -> np.ndarray:
    """Points that break the clearance guarantee (or whose segments enter an occupied cell)."""
    tol = 1e-9 * grid.resolution
    bad = obstacle_distance(grid, path) < required - tol
    bad |= ~grid.contains(path)
    # Sub-samples catch a segment clipping an occupied corner between two good points, which
    # point checks alone miss when the clearance is below a cell.
    fractions = np.array([0.25, 0.5, 0.75])
    sub = path[:-1, None, :] + fractions[None, :, None] * np.diff(path, axis=0)[:, None, :]
    seg_bad = (grid.is_occupied(sub) | ~grid.contains(sub)).any(axis=1)
    bad[:-1] |= seg_bad
    bad[1:] |= seg_bad
    return bad


def _window(bad: np.ndarray, half_width: float) -> np.ndarray:
    """A smooth weight, 1 on ``bad`` points and falling to 0 over ``half_width`` points."""
    idx = np.arange(len(bad), dtype=float)
    centres = np.flatnonzero(bad).astype(float)
    # Distance to the nearest offender via the sorted offender list: O(N log N) memory-light.
    after = np.minimum(np.searchsorted(centres, idx), len(centres) - 1)
    before = np.maximum(after - 1, 0)
    gap = np.minimum(np.abs(idx - centres[after]), np.abs(idx - centres[before]))
    return np.where(gap < half_width, 0.5 * (1 + np.cos(np.pi * gap / half_width)), 0.0)


def chomp(
    grid: GridMap,
    path_points: np.ndarray,
    clearance: float = 0.0,
    config: ChompConfig | None = None,
) -> np.ndarray:
    """Smooths a collision-free polyline with CHOMP, keeping its clearance.

    The polyline is resampled every ``config.spacing`` cells into ``N`` points (the
    *reference* points), the interior points are optimised with both ends fixed, and the
    result is resampled evenly to ``N`` points again. Point ``i`` of the result must keep
    ``min(clearance, d(reference_i))`` distance to every occupied cell centre, stay in the
    map, and its segments must not enter an occupied cell. Where it does not, the obstacle
    weight is multiplied around the offenders and the descent resumed
    (``config.escalations`` times); what is still wrong is blended toward the reference
    points over a cosine window, more strongly and widely round by round; as a last resort
    the reference points themselves are returned (they satisfy it by construction).

    Args:
        grid: The map.
        path_points: ``(K, 2)`` world polyline, e.g. the A* path from start to goal
            [map units].
        clearance: Distance to occupied cell centres to keep [map units], >= 0.
        config: Parameters; ``None`` = defaults.

    Returns:
        ``(N, 2)`` smoothed world points, same ends as ``path_points``.
    """
    config = ChompConfig() if config is None else config
    clearance = float(clearance)
    if not np.isfinite(clearance) or clearance < 0:
        raise ValueError(f"clearance must be finite and >= 0, got {clearance!r}")
    points = np.asarray(path_points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 1:
        raise ValueError(f"path_points must be (K >= 1, 2), got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("path_points contain NaN or inf")
    steps = np.hypot(*np.diff(points, axis=0).T)
    total = float(np.sum(steps))
    if total == 0.0:
        return points[:1].copy()
    res = grid.resolution
    count = max(2, int(np.ceil(total / (config.spacing * res))) + 1)
    reference = resample_count(points, count)
    if count < 3:
        return reference
    origin = np.asarray(grid.origin)
    z = (reference - origin) / res
    ds = total / res / (count - 1)
    occupied = grid.occupancy
    field = _signed_field(occupied) if occupied.any() else np.zeros(occupied.shape)
    weights = np.full(count - 2, config.obstacle_weight if occupied.any() else 0.0)
    eps = clearance / res + config.epsilon_margin
    band = _smoothness_hessian(count - 2, ds, config.velocity_weight, config.acceleration_weight)
    required = np.minimum(clearance, obstacle_distance(grid, reference))
    free = z[1:-1].copy()
    half = config.repair_width / config.spacing
    for round_ in range(int(config.escalations) + 1):
        problem = _Problem(field, z[[0, -1]], ds, eps, config, weights)
        free, _ = _descend(problem, free, band, config)
        optimised = origin + problem.full(free) * res
        optimised[0], optimised[-1] = reference[0], reference[-1]
        smooth = resample_count(optimised, count)
        bad = _violations(grid, smooth, required)
        if not bad.any() or round_ == config.escalations or not weights.any():
            break
        # Stiffen the obstacle term around the offenders and continue from where the descent
        # stopped: this keeps the path smooth, where blending toward the A* path would not.
        weights = weights * (1.0 + (config.escalation_factor - 1.0) * _window(bad, half)[1:-1])
    return _repair(grid, smooth, reference, required, config)


def _repair(grid, smooth, reference, required, config: ChompConfig) -> np.ndarray:
    """Blends ``smooth`` toward ``reference`` until every point meets ``required``.

    Each round the blend weight over a cosine window around the offenders rises by a
    quarter, so a small violation costs a small distortion; from the fourth round on the
    offenders sit on the reference, which is valid, and the windows widen. Weights never
    decrease, so a point once on the reference stays there.
    """
    weight = np.zeros(len(smooth))
    half = config.repair_width / config.spacing
    path = smooth
    for round_ in range(int(config.repair_rounds) + 1):
        bad = _violations(grid, path, required)
        if not bad.any():
            return path
        if round_ == config.repair_rounds:
            break
        level = min(1.0, 0.25 * (round_ + 1))
        width = half * max(1.0, round_ - 2.0)
        weight = np.maximum(weight, level * _window(bad, width))
        path = (1 - weight)[:, None] * smooth + weight[:, None] * reference
    return reference.copy()
