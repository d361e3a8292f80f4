"""Stage-cost terms of the reward (compiled; one column per named term).

The env's reward for robot ``i`` is ``-sum_k weight_k * term_k[i]`` with the weights taken
from :class:`vform_env.config.EnvConfig` fields of the same names as :data:`TERM_NAMES`.
Every term is evaluated on the *true* state, so that noise never changes what is scored:

* ``formation`` — squared distance to the robot's target plus its squared wrapped heading
  error;
* ``consensus`` — over every topology edge the robot is on (parent and children): squared
  error of the distance to the other robot against ``d_ref``, plus the squared wrapped
  heading difference;
* ``obstacle`` — the paper's log barrier ``-log((d - inner) / (outer - inner))`` summed over
  the nearby obstacle cells, zero beyond ``outer`` and capped at ``-log(1e-3) ~ 6.9`` from
  ``inner`` inwards (the controller's ``1e6`` plateau would swamp every other term);
* ``effort`` — ``|v|^2`` of the applied command;
* ``collision`` — contacts that began this step.
"""

from __future__ import annotations

import numba
import numpy as np

from vform_model.geometry import wrap_to_pi

__all__ = ["TERM_NAMES", "barrier", "stage_terms"]

TERM_NAMES = ("formation", "consensus", "obstacle", "effort", "collision")
RHO_FLOOR = 1e-3


@numba.njit(cache=True)
def barrier(distance: float, inner: float, outer: float) -> float:
    """The capped log barrier of one obstacle cell at ``distance`` [map units]."""
    if distance >= outer:
        return 0.0
    rho = max((distance - inner) / (outer - inner), RHO_FLOOR)
    return -np.log(rho)


@numba.njit(cache=True)
def stage_terms(
    poses: np.ndarray,
    targets: np.ndarray,
    edges: np.ndarray,
    edge_distance: np.ndarray,
    cells: np.ndarray,
    cell_count: np.ndarray,
    commands: np.ndarray,
    new_collisions: np.ndarray,
    obstacle_radius: float,
    safety_radius: float,
    out: np.ndarray,
) -> None:
    """Writes the terms into ``out`` ``(N, 5)``, columns in :data:`TERM_NAMES` order.

    Args:
        poses: ``(N, 3)`` true poses.
        targets: ``(N, 3)`` targets from the true state.
        edges: ``(E, 2)`` topology edges ``(child, parent)``.
        edge_distance: ``(E,)`` desired distance of each edge [map units].
        cells: ``(N, K, 2)`` nearby obstacle-cell centres.
        cell_count: ``(N,)`` valid entries of ``cells``.
        commands: ``(N, 3)`` applied body-frame commands.
        new_collisions: ``(N,)`` contacts that began this step.
        obstacle_radius: Where the barrier caps [map units].
        safety_radius: Where the barrier vanishes [map units].
        out: ``(N, 5)`` output.
    """
    out[:] = 0.0
    for i in range(poses.shape[0]):
        ex, ey = poses[i, 0] - targets[i, 0], poses[i, 1] - targets[i, 1]
        out[i, 0] = ex * ex + ey * ey + wrap_to_pi(poses[i, 2] - targets[i, 2]) ** 2
        for k in range(cell_count[i]):
            d = np.hypot(cells[i, k, 0] - poses[i, 0], cells[i, k, 1] - poses[i, 1])
            out[i, 2] += barrier(d, obstacle_radius, safety_radius)
        out[i, 3] = commands[i, 0] ** 2 + commands[i, 1] ** 2 + commands[i, 2] ** 2
        out[i, 4] = new_collisions[i]
    for e in range(edges.shape[0]):
        a, b = edges[e, 0], edges[e, 1]
        gap = np.hypot(poses[a, 0] - poses[b, 0], poses[a, 1] - poses[b, 1])
        cost = (gap - edge_distance[e]) ** 2 + wrap_to_pi(poses[a, 2] - poses[b, 2]) ** 2
        out[a, 1] += cost
        out[b, 1] += cost
