"""The data of one robot's local DMPC problem at one control step.

What :func:`controllers.local.solve_local` solves and :mod:`controllers.cost` evaluates:
the robot's measured pose, its anchor (the reference, or its virtual leader's prediction),
its neighbours' predictions, nearby obstacle cells and nearby robots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from controllers.config import DMPCConfig
from vform_model.geometry import offset_point

__all__ = ["LocalProblem", "select_obstacles"]


@dataclass(frozen=True, eq=False)
class LocalProblem:
    """Data of one robot's local problem at one control step (arrays are float64, treat
    them as immutable).

    Attributes:
        config: Cost parameters (and default solver settings).
        z0: ``(3,)`` measured pose.
        anchor: ``(H+1, 3)`` predicted states of the robot's (virtual) leader for
            ``h = 0..H``; for the physical leader its reference trajectory samples.
        offset: ``(2,)`` desired position in the anchor's body frame (zeros for the leader);
            :attr:`target` composes it with every anchor pose.
        track: Whether the formation term is active (False: paper-literal second layer).
        neighbours: ``(K, H+1, 3)`` predicted states of the consensus neighbours (K >= 0).
        neighbour_distance: ``(K,)`` desired distances ``d_ref,ij`` [map units].
        obstacles: ``(M, 2)`` centres of the nearest obstacle cells, ``M <= max_obstacles``.
        others: ``(R, H+1, 3)`` positions of other nearby robots (and moving obstacles) over
            the horizon, for the separation term (R >= 0).
        others_radius: ``(R,)`` how much larger than a robot each of ``others`` is [map
            units]: 0 for a robot (the default), a moving disc's radius minus the robot's.
    """

    config: DMPCConfig
    z0: np.ndarray
    anchor: np.ndarray
    offset: np.ndarray | None = None
    track: bool = True
    neighbours: np.ndarray | None = None
    neighbour_distance: np.ndarray | None = None
    obstacles: np.ndarray | None = None
    others: np.ndarray | None = None
    others_radius: np.ndarray | None = None

    def __post_init__(self) -> None:
        H = self.config.horizon
        defaults = {
            "offset": np.zeros(2),
            "neighbours": np.zeros((0, H + 1, 3)),
            "neighbour_distance": np.zeros(0),
            "obstacles": np.zeros((0, 2)),
            "others": np.zeros((0, H + 1, 3)),
            "others_radius": None,
        }
        names = (
            "z0",
            "anchor",
            "offset",
            "neighbours",
            "neighbour_distance",
            "obstacles",
            "others",
            "others_radius",
        )
        for name in names:
            value = getattr(self, name)
            if name == "others_radius" and value is None:
                value = np.zeros(len(self.others))
            value = defaults[name] if value is None else value
            arr = np.ascontiguousarray(value, dtype=np.float64)
            # One reduction: NaN and inf survive a sum (inf - inf is NaN); the exact test only
            # when the sum is not finite, so huge finite values whose sum overflows pass.
            if not (np.isfinite(arr.sum()) or np.isfinite(arr).all()):
                raise ValueError(f"LocalProblem.{name} contains non-finite values")
            object.__setattr__(self, name, arr)
        K = self.neighbours.shape[0] if self.neighbours.ndim == 3 else -1
        expected = {
            "z0": (3,),
            "anchor": (H + 1, 3),
            "offset": (2,),
            "neighbours": (K, H + 1, 3),
            "neighbour_distance": (K,),
            "obstacles": (self.obstacles.shape[0] if self.obstacles.ndim else -1, 2),
            "others": (self.others.shape[0] if self.others.ndim == 3 else -1, H + 1, 3),
            "others_radius": (self.others.shape[0] if self.others.ndim == 3 else -1,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"LocalProblem.{name} must have shape {shape} (H={H}), "
                    f"got {getattr(self, name).shape}"
                )
        if self.obstacles.shape[0] > self.config.max_obstacles:
            raise ValueError(
                f"LocalProblem.obstacles has {self.obstacles.shape[0]} cells, more than "
                f"max_obstacles={self.config.max_obstacles}; use select_obstacles()"
            )
        object.__setattr__(self, "track", bool(self.track))
        target = np.empty((H + 1, 3))
        _slot_targets(self.anchor, self.offset, target)
        object.__setattr__(self, "_target", target)

    @property
    def target(self) -> np.ndarray:
        """``(H+1, 3)`` formation reference: slot position ``T[h]`` and anchor heading."""
        return self._target

    def arrays(self) -> tuple:
        """The arguments of :func:`cost_and_grad` between ``V`` and ``smooth``."""
        return (
            self.z0,
            self._target,
            self.track,
            self.neighbours,
            self.neighbour_distance,
            self.obstacles,
            self.others,
            self.others_radius,
            self.config._packed_parameters,
        )


@njit(cache=True)
def _slot_targets(anchor, offset, out):
    """``out[h] = (anchor[h] composed with offset, anchor heading)`` for every stage ``h``."""
    # Compiled: one call per problem costs less than numpy's temporaries for six rows.
    for h in range(anchor.shape[0]):
        x, y, theta = anchor[h, 0], anchor[h, 1], anchor[h, 2]
        out[h, 0], out[h, 1] = offset_point(x, y, theta, offset[0], offset[1])
        out[h, 2] = theta


def select_obstacles(cells: np.ndarray, position: np.ndarray, config: DMPCConfig) -> np.ndarray:
    """The at most ``K_near`` cells nearest ``position`` within ``r_filter`` (section 4.1.3).

    Args:
        cells: ``(N, 2)`` obstacle cell centres.
        position: ``(2,)`` the robot's measured position.
        config: Supplies ``obstacle_filter_radius`` and ``max_obstacles``.

    Returns:
        ``(M, 2)`` cells sorted by distance, ``M <= max_obstacles``.
    """
    cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    dist2 = np.sum((cells - np.asarray(position, dtype=np.float64)[:2]) ** 2, axis=1)
    inside = np.flatnonzero(dist2 <= config.obstacle_filter_radius**2)
    order = inside[np.argsort(dist2[inside], kind="stable")][: config.max_obstacles]
    return np.ascontiguousarray(cells[order])
