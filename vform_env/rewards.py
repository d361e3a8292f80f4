"""The reward's terms (compiled; one column per named term), for each of the two rewards.

The env's reward for robot ``i`` is ``-sum_k weight_k * term_k[i]`` with the weights taken
from :class:`vform_env.config.EnvConfig` fields of the same names as the terms. Which terms
is the ``reward`` option's choice (:data:`REWARD_TERMS`): ``"paper"``, the DMPC's stage cost
(:data:`TERM_NAMES`, :func:`stage_terms`; VFormation-v1's reward), or ``"learning"``, bounded
terms made for learning (:data:`LEARNING_TERMS`, :func:`learning_terms`; v2's). Every term
is evaluated on the *true* state, so that noise never changes what is scored. What
``vform compare`` scores never reads a reward: rewards are for learning only.

``paper`` (unbounded: squared distances, a sum of up to ``max_obstacles`` barriers):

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

``learning``, every term in ``[0, 1]``, so a step's reward is in ``[-sum of the weights, 0]``
(lengths are in map units, and the two length options scale with ``length_scale``):

* ``tracking`` — ``0.7 tanh(e / s) + 0.3 tanh(e / 10 s)`` of the distance ``e`` to the
  robot's target, ``s`` = ``tracking_scale``: steep near the target (precision), with a tail
  that still pulls a robot left far behind (a term saturated at a few ``s`` would leave it
  no reason to catch up);
* ``heading`` — ``|wrap(theta - theta_target)| / pi``;
* ``clearance`` — ``(1 - g / m)^2`` where the robot's disc comes within ``m`` =
  ``clearance_margin`` of an obstacle (``g``: the gap between its disc and the nearest
  obstacle cell's square, or a sensed moving disc), 0 farther out, 1 at contact;
* ``separation`` — the same of the gap to the nearest robot the range sensor lists;
* ``contact`` — 1 if a contact began this step, else 0;
* ``control`` — ``|command / bound|^2 / 3``, the applied command against the action box.
"""

from __future__ import annotations

import numba
import numpy as np

from vform_model.geometry import wrap_to_pi

__all__ = [
    "LEARNING_TERMS",
    "REWARDS",
    "REWARD_TERMS",
    "TERM_NAMES",
    "barrier",
    "learning_terms",
    "square_gap",
    "stage_terms",
]

TERM_NAMES = ("formation", "consensus", "obstacle", "effort", "collision")
"""The paper reward's terms (the ``reward="paper"`` option)."""
LEARNING_TERMS = ("tracking", "heading", "clearance", "separation", "contact", "control")
"""The learning reward's terms (the ``reward="learning"`` option)."""
REWARD_TERMS = {"paper": TERM_NAMES, "learning": LEARNING_TERMS}
"""Each reward's terms, by the ``reward`` option's value."""
REWARDS = tuple(REWARD_TERMS)
RHO_FLOOR = 1e-3
# The tracking term's far tail: its share, and its scale in tracking scales.
_TAIL, _TAIL_SCALE = 0.3, 10.0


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


@numba.njit(cache=True)
def square_gap(x: float, y: float, cx: float, cy: float, half: float) -> float:
    """Distance from ``(x, y)`` to the axis-aligned square of half-side ``half`` centred at
    ``(cx, cy)`` (0 inside it) [map units]: an obstacle cell's."""
    gx = max(abs(x - cx) - half, 0.0)
    gy = max(abs(y - cy) - half, 0.0)
    return np.hypot(gx, gy)


@numba.njit(cache=True)
def _proximity(gap: float, margin: float) -> float:
    """``(1 - gap / margin)^2`` within ``margin``, 0 beyond, 1 at or past contact."""
    if gap >= margin:
        return 0.0
    if gap <= 0.0:
        return 1.0
    u = 1.0 - gap / margin
    return u * u


@numba.njit(cache=True)
def learning_terms(
    poses: np.ndarray,
    targets: np.ndarray,
    cells: np.ndarray,
    cell_count: np.ndarray,
    cell_half: float,
    moving_position: np.ndarray,
    moving_radius: np.ndarray,
    moving_mask: np.ndarray,
    nearby_index: np.ndarray,
    commands: np.ndarray,
    bound: np.ndarray,
    new_collisions: np.ndarray,
    robot_radius: float,
    tracking_scale: float,
    clearance_margin: float,
    out: np.ndarray,
) -> None:
    """Writes the learning reward's terms into ``out`` ``(N, 6)``, columns in
    :data:`LEARNING_TERMS` order (the module docstring), each in ``[0, 1]``.

    Args:
        poses: ``(N, 3)`` true poses.
        targets: ``(N, 3)`` targets from the true state.
        cells: ``(N, K, 2)`` obstacle-cell centres found around each robot.
        cell_count: ``(N,)`` valid entries of ``cells`` (a count above K: all K).
        cell_half: Half a cell's side (half the map's resolution) [map units].
        moving_position: ``(N, P, 2)`` the moving obstacles each robot senses.
        moving_radius: ``(N, P)`` their radii.
        moving_mask: ``(N, P)`` which slots hold one.
        nearby_index: ``(N, R)`` the robots each range sensor lists, ``-1`` padding.
        commands: ``(N, 3)`` applied body-frame commands.
        bound: ``(3,)`` the action box's upper bounds.
        new_collisions: ``(N,)`` contacts that began this step.
        robot_radius: [map units].
        tracking_scale: ``s`` of the tracking term [map units].
        clearance_margin: ``m`` of the clearance and separation terms [map units].
        out: ``(N, 6)`` output.
    """
    n = poses.shape[0]
    slots = cells.shape[1]
    for i in range(n):
        x, y = poses[i, 0], poses[i, 1]
        e = np.hypot(x - targets[i, 0], y - targets[i, 1])
        out[i, 0] = (1.0 - _TAIL) * np.tanh(e / tracking_scale) + _TAIL * np.tanh(
            e / (_TAIL_SCALE * tracking_scale)
        )
        out[i, 1] = abs(wrap_to_pi(poses[i, 2] - targets[i, 2])) / np.pi
        gap = np.inf
        for k in range(min(cell_count[i], slots)):
            gap = min(gap, square_gap(x, y, cells[i, k, 0], cells[i, k, 1], cell_half))
        for q in range(moving_mask.shape[1]):
            if moving_mask[i, q]:
                d = np.hypot(moving_position[i, q, 0] - x, moving_position[i, q, 1] - y)
                gap = min(gap, d - moving_radius[i, q])
        out[i, 2] = _proximity(gap - robot_radius, clearance_margin)
        gap = np.inf
        for k in range(nearby_index.shape[1]):
            j = nearby_index[i, k]
            if j < 0:
                break
            gap = min(gap, np.hypot(poses[j, 0] - x, poses[j, 1] - y))
        out[i, 3] = _proximity(gap - 2.0 * robot_radius, clearance_margin)
        out[i, 4] = 1.0 if new_collisions[i] > 0 else 0.0
        u = commands[i, 0] / bound[0]
        v = commands[i, 1] / bound[1]
        w = commands[i, 2] / bound[2]
        out[i, 5] = (u * u + v * v + w * w) / 3.0
