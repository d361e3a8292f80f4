"""V-formation geometry and the layered virtual-leader topology (paper section 2.2).

Robots are indexed ``0 .. N-1``. The physical leader sits at the apex (by default the middle
index, the paper's robot 3 of 5, i.e. ``robot_2``). Robots with a lower index form the
*left* branch, those with a higher index the *right* branch; along each branch the robot
nearest the leader comes first::

    N = 5, leader 2:      robot_0                 (left,  depth 2)
                             robot_1              (left,  depth 1)
                                robot_2  --> x    (leader, heading along +x)
                             robot_3              (right, depth 1)
                          robot_4                 (right, depth 2)

The follower at depth ``k`` of a branch sits at ``(-k s cos a, +-k s sin a)`` in the leader's
body frame (``s`` = spacing, ``a`` = half-angle of the V, ``+`` on the left branch).

Topology (directed graph, ``adjacency[i, j] = 1`` when robot ``i`` receives from ``j``): the
leader sends only to the first robot of each branch, and each follower is the *virtual leader*
(``parent``) of the next one down its branch. Only predicted state sequences travel along
these edges.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numba
import numpy as np

from vform_model.geometry import offset_point
from vform_model.validation import is_int, is_real, require

__all__ = ["MAX_ROBOTS", "Formation", "FormationSpec", "reform"]

# The env keeps (N, N) pairwise arrays (200 MB of float64 at this size) and the DMPC one
# problem per robot; 5000 leaves room for the 1,001-robot scaling runs.
MAX_ROBOTS = 5000

NeighbourMode = Literal["in", "undirected"]


@numba.njit(cache=True)
def _virtual_leader_targets(
    poses: np.ndarray,
    leader: int,
    leader_target: np.ndarray,
    parent: np.ndarray,
    offsets: np.ndarray,
    out: np.ndarray,
) -> None:
    """Writes each robot's target pose into ``out`` ``(N, 3)``.

    The leader's target is ``leader_target``; follower ``i``'s is its parent's pose composed
    with ``offsets[i] - offsets[parent[i]]`` in the parent's frame, heading the parent's.
    """
    for i in range(poses.shape[0]):
        p = parent[i]
        if p < 0:
            continue
        rx = offsets[i, 0] - offsets[p, 0]
        ry = offsets[i, 1] - offsets[p, 1]
        out[i, 0], out[i, 1] = offset_point(poses[p, 0], poses[p, 1], poses[p, 2], rx, ry)
        out[i, 2] = poses[p, 2]
    out[leader, 0] = leader_target[0]
    out[leader, 1] = leader_target[1]
    out[leader, 2] = leader_target[2]


@numba.njit(cache=True)
def _slot_poses(leader_pose: np.ndarray, offsets: np.ndarray, out: np.ndarray) -> None:
    """Writes every robot's slot, ``offsets[i]`` composed with ``leader_pose``, into ``out``."""
    x, y, theta = leader_pose[0], leader_pose[1], leader_pose[2]
    for i in range(offsets.shape[0]):
        out[i, 0], out[i, 1] = offset_point(x, y, theta, offsets[i, 0], offsets[i, 1])
        out[i, 2] = theta


@numba.njit(cache=True)
def _slot_poses_many(leader_poses: np.ndarray, offsets: np.ndarray, out: np.ndarray) -> None:
    """:func:`_slot_poses` for each row of ``leader_poses`` ``(R, 3)`` into ``out[r]``."""
    for r in range(leader_poses.shape[0]):
        _slot_poses(leader_poses[r], offsets, out[r])


@dataclass(frozen=True)
class FormationSpec:
    """What V to fly. Invalid specs raise ``ValueError`` at construction.

    Attributes:
        num_robots: Number of robots ``N >= 2`` (leader included).
        spacing: Distance between consecutive robots along a branch [map units].
        half_angle_deg: Angle between each branch and the leader's backward axis [deg],
            in ``(0, 90]``.
        leader_index: Index of the physical leader; ``None`` means the middle robot
            ``N // 2``.
    """

    num_robots: int = 5
    spacing: float = 2.0
    half_angle_deg: float = 45.0
    leader_index: int | None = None

    def __post_init__(self) -> None:
        n = self.num_robots
        require("num_robots", is_int(n), "an integer", n)
        require("num_robots", 2 <= n <= MAX_ROBOTS, f"in [2, {MAX_ROBOTS}]", n)
        spacing, angle, leader = self.spacing, self.half_angle_deg, self.leader_index
        require("spacing", is_real(spacing) and spacing > 0, "a positive finite number", spacing)
        require("half_angle_deg", is_real(angle) and 0.0 < angle <= 90.0, "in (0, 90]", angle)
        require(
            "leader_index",
            leader is None or (is_int(leader) and 0 <= leader < n),
            f"None or an int in [0, {n - 1}]",
            leader,
        )

    @property
    def leader(self) -> int:
        """The physical leader's index."""
        return self.num_robots // 2 if self.leader_index is None else int(self.leader_index)

    def build(self) -> Formation:
        """Computes offsets and topology for this spec."""
        return Formation.from_spec(self)


@dataclass(frozen=True)
class Formation:
    """A built V-formation: offsets plus the layered virtual-leader topology.

    Attributes:
        spec: The spec this was built from.
        offsets: ``(N, 2)`` desired position of each robot in the leader's body frame
            [map units]; the leader's row is zero.
        parent: ``(N,)`` index of each robot's (virtual) leader; ``-1`` for the leader.
        layer: ``(N,)`` depth in the tree, 0 for the leader.
        branch: ``(N,)`` +1 left branch, -1 right branch, 0 leader.
        adjacency: ``(N, N)`` ``adjacency[i, j] = 1`` when ``i`` receives from ``j``.
    """

    spec: FormationSpec
    offsets: np.ndarray = field(repr=False)
    parent: np.ndarray = field(repr=False)
    layer: np.ndarray = field(repr=False)
    branch: np.ndarray = field(repr=False)
    adjacency: np.ndarray = field(repr=False)

    @classmethod
    def from_spec(cls, spec: FormationSpec) -> Formation:
        n, lead = spec.num_robots, spec.leader
        angle = np.deg2rad(spec.half_angle_deg)
        offsets = np.zeros((n, 2))
        parent = np.full(n, -1, dtype=np.int64)
        layer = np.zeros(n, dtype=np.int64)
        branch = np.zeros(n, dtype=np.int64)
        for side, members in ((+1, range(lead - 1, -1, -1)), (-1, range(lead + 1, n))):
            previous = lead
            for depth, robot in enumerate(members, start=1):
                offsets[robot] = (
                    -depth * spec.spacing * np.cos(angle),
                    side * depth * spec.spacing * np.sin(angle),
                )
                parent[robot], layer[robot], branch[robot] = previous, depth, side
                previous = robot
        adjacency = np.zeros((n, n), dtype=np.int8)
        followers = np.flatnonzero(parent >= 0)
        adjacency[followers, parent[followers]] = 1
        for array in (offsets, parent, layer, branch, adjacency):
            array.setflags(write=False)
        return cls(spec, offsets, parent, layer, branch, adjacency)

    @property
    def num_robots(self) -> int:
        return self.spec.num_robots

    @property
    def leader(self) -> int:
        return self.spec.leader

    @property
    def num_layers(self) -> int:
        """Number of layers, leader included."""
        return int(self.layer.max()) + 1

    def children(self, robot: int) -> list[int]:
        """Robots whose virtual leader is ``robot`` (they receive from it)."""
        return [int(j) for j in np.flatnonzero(self.parent == robot)]

    def neighbours(self, robot: int, mode: NeighbourMode = "in") -> list[int]:
        """The neighbour set ``N_i`` of ``robot``.

        Args:
            robot: Robot index.
            mode: ``"in"`` — robots that ``robot`` receives from (its parent only, the
                information a directed topology really delivers); ``"undirected"`` — parent
                and children (assumes children also send their predictions upward).
        """
        if mode not in ("in", "undirected"):
            raise ValueError(f"neighbour mode must be 'in' or 'undirected', got {mode!r}")
        incoming = [int(j) for j in np.flatnonzero(self.adjacency[robot])]
        if mode == "in":
            return incoming
        return incoming + self.children(robot)

    def layers(self) -> list[list[int]]:
        """Robots grouped by layer, leader first: the Gauss-Seidel update order."""
        return [[int(i) for i in np.flatnonzero(self.layer == k)] for k in range(self.num_layers)]

    def reference_distance(self, i: int, j: int) -> float:
        """Desired distance ``d_ref,ij`` between robots ``i`` and ``j`` [map units]."""
        return float(np.hypot(*(self.offsets[i] - self.offsets[j])))

    def relative_offset(self, robot: int) -> np.ndarray:
        """Desired position of ``robot`` in its parent's body frame (zero for the leader)."""
        p = self.parent[robot]
        return np.zeros(2) if p < 0 else self.offsets[robot] - self.offsets[p]

    def slot_poses(self, leader_pose: np.ndarray) -> np.ndarray:
        """``(N, 3)`` desired world poses of every robot for a given leader pose."""
        out = np.empty((self.num_robots, 3))
        _slot_poses(np.asarray(leader_pose, dtype=float), self.offsets, out)
        return out

    def slot_poses_along(self, leader_poses: np.ndarray) -> np.ndarray:
        """``(R, N, 3)``: :meth:`slot_poses` for each of ``R`` leader poses ``(R, 3)``."""
        leader_poses = np.ascontiguousarray(leader_poses, dtype=float)
        out = np.empty((len(leader_poses), self.num_robots, 3))
        _slot_poses_many(leader_poses, self.offsets, out)
        return out

    def virtual_leader_targets(self, poses: np.ndarray, leader_target: np.ndarray) -> np.ndarray:
        """Each robot's desired pose given the others' poses (what its errors are measured against).

        The leader's target is ``leader_target`` (its reference); follower ``i``'s target is
        its parent's pose composed with :meth:`relative_offset`, heading equal to the parent's.

        Args:
            poses: ``(N, 3)`` current poses.
            leader_target: ``(3,)`` the leader's reference pose.

        Returns:
            ``(N, 3)`` target poses.
        """
        targets = np.empty((self.num_robots, 3))
        _virtual_leader_targets(
            np.asarray(poses, dtype=float),
            self.leader,
            np.asarray(leader_target, dtype=float),
            self.parent,
            self.offsets,
            targets,
        )
        return targets


def reform(spec: FormationSpec, alive: Sequence[int]) -> tuple[Formation, np.ndarray]:
    """The V that the robots ``alive`` (indices into ``spec``'s V) re-form after failures.

    One rule, shared by the env (which re-assigns slots and topology) and the controllers
    (which must agree with it without being told): the survivors keep their order along
    the V (robot ``0`` is the left wing tip, ``N - 1`` the right one) and fly a V of
    ``len(alive)`` robots with the same spacing and branch angle. The leader stays the
    leader while alive; otherwise the survivor of the lowest layer takes over, the left one
    on a tie (the lower index). So a first-layer robot lost on one side shortens that
    branch by one, the robots behind it moving up a layer.

    Args:
        spec: The V before the failures.
        alive: The surviving robots, at least two.

    Returns:
        ``(formation, members)``: the survivors' V (robot ``k`` of it is ``members[k]`` of the
        original one) and ``members``, ``alive`` sorted, as an int64 array.
    """
    members = np.array(sorted({int(i) for i in alive}), dtype=np.int64)
    n = spec.num_robots
    if len(members) < 2 or members[0] < 0 or members[-1] >= n:
        raise ValueError(
            f"a V needs at least two robots of the {n}: cannot re-form with {members.tolist()}"
        )
    old = spec.build()
    if old.leader in members:
        leader = old.leader
    else:
        leader = min(members.tolist(), key=lambda i: (int(old.layer[i]), i))
    reformed = FormationSpec(
        num_robots=len(members),
        spacing=spec.spacing,
        half_angle_deg=spec.half_angle_deg,
        leader_index=int(np.flatnonzero(members == leader)[0]),
    )
    return reformed.build(), members
