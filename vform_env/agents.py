"""What the env derives once about its agents, at construction: their topology in the form the
compiled kernels read, their role features, and the check that their start poses fit the map.

Everything built here is immutable (a frozen dataclass of read-only arrays), so copies of an
env share it. Agents are robot indices here; names are the env's business.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vform_env.gridmap import GridMap
from vform_model.formation import Formation

__all__ = ["AgentTopology", "check_start_poses"]


def _read_only(array: np.ndarray, dtype: type = float) -> np.ndarray:
    """A read-only copy: copies of an env share these tables."""
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class AgentTopology:
    """The formation's topology, per agent, as the env's observations and rewards use it.

    Attributes:
        edges: ``(E, 2)`` topology edges ``(child, parent)``.
        edge_distance: ``(E,)`` desired distance of each edge [map units].
        max_neighbours: Neighbour slots in an observation: the most neighbours (parent and
            children) any robot has.
        slot_owner: ``(N, max_neighbours)`` each robot's neighbours, parent first, ``-1``
            for an empty slot.
        role: ``(N, 3)`` float32 role features ``[is_leader, branch, layer / max_layer]``.
    """

    edges: np.ndarray
    edge_distance: np.ndarray
    max_neighbours: int
    slot_owner: np.ndarray
    role: np.ndarray

    @classmethod
    def from_formation(cls, formation: Formation) -> AgentTopology:
        """The topology of ``formation``, neighbours being parent and children."""
        f, n = formation, formation.num_robots
        followers = np.flatnonzero(f.parent >= 0)
        edges = np.column_stack((followers, f.parent[followers]))
        edge_distance = [f.reference_distance(i, j) for i, j in edges]
        neighbours = [f.neighbours(i, "undirected") for i in range(n)]
        max_neighbours = max(len(nb) for nb in neighbours)
        slot_owner = np.full((n, max_neighbours), -1, dtype=np.int64)
        for i, nb in enumerate(neighbours):
            slot_owner[i, : len(nb)] = nb
        max_layer = max(1, int(f.layer.max()))
        role = np.column_stack((np.arange(n) == f.leader, f.branch, f.layer / max_layer))
        return cls(
            edges=_read_only(edges, np.int64),
            edge_distance=_read_only(edge_distance),
            max_neighbours=max_neighbours,
            slot_owner=_read_only(slot_owner, np.int64),
            role=_read_only(role, np.float32),
        )


def check_start_poses(grid: GridMap, poses: np.ndarray, robot_radius: float) -> None:
    """Refuses start poses outside the map, inside an obstacle, or overlapping each other.

    Raises:
        ValueError: Naming the first robot (or pair) at fault and where.
    """
    inside = grid.contains(poses[:, :2])
    clearance = grid.clearance(poses[:, :2], robot_radius)
    for i, pose in enumerate(poses):
        where = f"({pose[0]:.2f}, {pose[1]:.2f})"
        if not inside[i]:
            raise ValueError(f"robot_{i}: start position {where} is outside the map")
        if clearance[i] <= 0:
            raise ValueError(f"robot_{i}: start position {where} is inside an obstacle")
    gaps = poses[:, None, :2] - poses[None, :, :2]
    distance = np.hypot(gaps[..., 0], gaps[..., 1]) + np.eye(len(gaps)) * 1e9
    if distance.min() <= 2 * robot_radius:
        i, j = np.unravel_index(np.argmin(distance), distance.shape)
        raise ValueError(f"robot_{i} and robot_{j} overlap at the start (spacing too small)")
