"""What the env derives about its agents: who follows whom (:class:`Lineup`), their topology
in the form the compiled kernels read, their role features, and the check that their start
poses fit the map.

Built at construction, and again when robots fail and the others re-form the V
(:func:`vform_model.formation.reform`). Everything built here is immutable (frozen
dataclasses of read-only arrays), so copies of an env share it. Agents are robot indices
here, always those of the original V (a failed robot keeps its index and is detached);
names are the env's business.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vform_env.gridmap import GridMap
from vform_model.formation import Formation, FormationSpec, reform

__all__ = ["AgentTopology", "Lineup", "check_start_poses"]


def _read_only(array: np.ndarray, dtype: type = float) -> np.ndarray:
    """A read-only copy: copies of an env share these tables."""
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Lineup:
    """The V flown now, in the original V's robot indices (``N`` rows; failed robots detached:
    no parent, layer 0, zero offsets, no branch).

    Attributes:
        formation: The survivors' V (its robot ``k`` is ``members[k]``).
        members: ``(N',)`` the surviving robots, sorted.
        alive: ``(N,)`` bool.
        leader: The physical leader.
        parent: ``(N,)`` each robot's virtual leader, ``-1`` for the leader and failed robots.
        layer: ``(N,)`` layer in the topology.
        branch: ``(N,)`` +1 left, -1 right, 0 leader (and failed).
        offsets: ``(N, 2)`` slot in the leader's body frame [map units].
        relative: ``(N, 2)`` slot in the parent's body frame [map units].
    """

    formation: Formation
    members: np.ndarray
    alive: np.ndarray
    leader: int
    parent: np.ndarray
    layer: np.ndarray
    branch: np.ndarray
    offsets: np.ndarray
    relative: np.ndarray

    @classmethod
    def of(cls, spec: FormationSpec, alive: np.ndarray | None = None) -> Lineup:
        """The V of ``spec``, or the one its ``alive`` robots re-form (all when ``None``)."""
        n = spec.num_robots
        if alive is None or np.all(alive):
            formation, members = spec.build(), np.arange(n, dtype=np.int64)
        else:
            formation, members = reform(spec, np.flatnonzero(alive))
        parent = np.full(n, -1, dtype=np.int64)
        local_parent = formation.parent
        follows = local_parent >= 0
        parent[members[follows]] = members[local_parent[follows]]
        layer, branch = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        layer[members], branch[members] = formation.layer, formation.branch
        offsets = np.zeros((n, 2))
        offsets[members] = formation.offsets
        relative = np.zeros((n, 2))
        for k, i in enumerate(members):
            relative[i] = formation.relative_offset(k)
        mask = np.zeros(n, dtype=bool)
        mask[members] = True
        return cls(
            formation=formation,
            members=_read_only(members, np.int64),
            alive=_read_only(mask, np.bool_),
            leader=int(members[formation.leader]),
            parent=_read_only(parent, np.int64),
            layer=_read_only(layer, np.int64),
            branch=_read_only(branch, np.int64),
            offsets=_read_only(offsets),
            relative=_read_only(relative),
        )

    def reference_distance(self, i: int, j: int) -> float:
        """Desired distance between robots ``i`` and ``j`` [map units]."""
        return float(np.hypot(*(self.offsets[i] - self.offsets[j])))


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
    def from_lineup(cls, lineup: Lineup, max_neighbours: int | None = None) -> AgentTopology:
        """The topology of ``lineup``, neighbours being parent and children (a failed robot
        has none and is nobody's).

        Args:
            lineup: Who follows whom.
            max_neighbours: Neighbour slots (``None``: the most any robot has); a re-formed
                V keeps the original V's, so that observations and infos keep their shapes.
        """
        f, n = lineup, len(lineup.parent)
        followers = np.flatnonzero(f.parent >= 0)
        edges = np.column_stack((followers, f.parent[followers]))
        edge_distance = [f.reference_distance(i, j) for i, j in edges]
        # Parent first, then children in index order: what Formation.neighbours lists.
        neighbours = [
            ([int(f.parent[i])] if f.parent[i] >= 0 else [])
            + [int(j) for j in np.flatnonzero(f.parent == i)]
            for i in range(n)
        ]
        most = max(len(nb) for nb in neighbours)
        max_neighbours = most if max_neighbours is None else max_neighbours
        if most > max_neighbours:
            raise ValueError(f"a robot has {most} neighbours, more than {max_neighbours} slots")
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
