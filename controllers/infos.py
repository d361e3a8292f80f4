"""Reading and checking what :class:`controllers.policy.DMPCPolicy` takes from ``infos``.

The policy runs every control period for every robot, so the checks are arranged to cost
almost nothing when the input is good: the poses are stacked and checked as one array,
each robot's obstacle cells get a shape test and one reduction, and only when something is
wrong does a slower pass find the robot and the value to name in the error. Measured on the
paper scenario: about 20 us per cycle for five robots (14 us more than reading without
checks), against a ~400 us cycle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["PolicyInputs", "read_infos"]

PolicyInputs = tuple[np.ndarray, list[np.ndarray], np.ndarray, list[list[int]]]
_F64 = np.dtype(np.float64)


def _all_finite(arr: np.ndarray) -> bool:
    # One reduction on the hot path (NaN and inf survive a sum, inf - inf is NaN); the exact
    # test only when the sum is not finite, so huge finite values whose sum overflows (with
    # numpy's overflow warning) are still accepted.
    return math.isfinite(arr.sum()) or bool(np.isfinite(arr).all())


def _as_float(agent: str, key: str, value) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}][{key!r}] is not an array of numbers ({exc})"
        ) from None


def _first_bad(arr: np.ndarray) -> str:
    """Where the first non-finite value of ``arr`` is, for an error message."""
    index = tuple(int(k) for k in np.argwhere(~np.isfinite(arr))[0])
    return f"{arr[index]} at index {index[0] if len(index) == 1 else index}"


def _entry(info: Mapping, agent: str, key: str):
    try:
        return info[key]
    except KeyError:
        raise ValueError(f"DMPCPolicy: infos[{agent!r}] has no {key!r} entry") from None


def _agent_infos(infos: Mapping, agents: Sequence[str], index: Mapping[str, int]) -> list:
    """``[infos[a] for a in agents]``, each a mapping, and no agent the team lacks."""
    try:  # fast path: a dict of dicts with exactly the team's agents
        rows = [infos[a] for a in agents]
        if len(infos) == len(agents) and all(type(row) is dict for row in rows):
            return rows
    except (KeyError, TypeError):
        pass
    if not isinstance(infos, Mapping):
        raise ValueError(f"DMPCPolicy: infos must be a dict of agents, got {type(infos).__name__}")
    missing = [a for a in agents if a not in infos]
    if missing:
        raise ValueError(
            f"DMPCPolicy: infos lack agent(s) {missing}: the DMPC drives the whole team"
        )
    if len(infos) != len(agents):
        unknown = [a for a in infos if a not in index]
        raise ValueError(
            f"DMPCPolicy: infos name agent(s) {unknown} this policy was not built for: it "
            f"drives {len(agents)} robots {list(agents)}; build it with "
            f"DMPCPolicy.from_env(env) for this env"
        )
    for agent in agents:
        if not isinstance(infos[agent], Mapping):
            raise ValueError(
                f"DMPCPolicy: infos[{agent!r}] must be a dict, got {type(infos[agent]).__name__}"
            )
    return [infos[a] for a in agents]


def _read_poses(rows: list, agents: Sequence[str]) -> np.ndarray:
    raw = [_entry(row, agent, "pose") for row, agent in zip(rows, agents, strict=True)]
    try:
        poses = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError):
        poses = None
    if poses is None or poses.shape != (len(agents), 3):
        # Slow path, only for bad input: find the robot whose pose is not (3,).
        checked = [_as_float(agent, "pose", pose) for agent, pose in zip(agents, raw, strict=True)]
        for agent, pose in zip(agents, checked, strict=True):
            if pose.shape != (3,):
                raise ValueError(
                    f"DMPCPolicy: infos[{agent!r}]['pose'] must have shape (3,) (x, y, theta), "
                    f"got {pose.shape}"
                )
        poses = np.stack(checked)
    if not _all_finite(poses):
        for agent, pose in zip(agents, poses, strict=True):
            if not np.isfinite(pose).all():
                raise ValueError(
                    f"DMPCPolicy: infos[{agent!r}]['pose'] is not finite: {pose.tolist()}"
                )
    return poses


def _read_obstacles(agent: str, value) -> np.ndarray:
    cells = _as_float(agent, "obstacles", value)
    if cells.ndim != 2 or cells.shape[1] != 2:
        if cells.size == 0:  # "no cells" in any shape, e.g. []
            return cells.reshape(0, 2)
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}]['obstacles'] must have shape (m, 2) (cell centres), "
            f"got {cells.shape}"
        )
    if cells.size and not _all_finite(cells):
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}]['obstacles'] holds a non-finite cell centre: "
            f"{_first_bad(cells)}"
        )
    return cells


def _read_reference(leader: str, value, horizon: int) -> np.ndarray:
    reference = _as_float(leader, "reference", value)
    if reference.ndim != 2 or reference.shape[1] != 3 or len(reference) < horizon + 1:
        raise ValueError(
            f"DMPCPolicy: infos[{leader!r}]['reference'] must have shape (>= {horizon + 1}, 3) "
            f"(the horizon H={horizon} needs H + 1 poses), got {reference.shape}"
        )
    reference = reference[: horizon + 1]
    if not _all_finite(reference):
        raise ValueError(
            f"DMPCPolicy: infos[{leader!r}]['reference'] is not finite: {_first_bad(reference)}"
        )
    return reference


def _read_nearby(agent: str, i: int, value, index: Mapping[str, int]) -> list[int]:
    # The env gives a tuple of names: test that first, the ABC check costs ~1 us.
    if type(value) is not tuple and (
        isinstance(value, (str, bytes)) or not isinstance(value, Sequence | np.ndarray)
    ):
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}]['nearby'] must be a sequence of agent names, "
            f"got {type(value).__name__}"
        )
    try:
        out = [index[name] for name in value]
    except (KeyError, TypeError):  # TypeError: an unhashable entry
        out = None
    if out is None or i in out:
        for name in value:  # slow path, only for bad input: name the culprit
            if not isinstance(name, str) or name not in index:
                raise ValueError(
                    f"DMPCPolicy: infos[{agent!r}]['nearby'] names {name!r}, which is not one "
                    f"of the team's agents {list(index)}"
                )
        raise ValueError(f"DMPCPolicy: infos[{agent!r}]['nearby'] lists the robot itself")
    return out


def read_infos(
    infos: Mapping,
    agents: Sequence[str],
    index: Mapping[str, int],
    leader: int,
    horizon: int,
) -> PolicyInputs:
    """Everything one DMPC cycle needs from ``infos``, checked.

    Args:
        infos: The env's per-agent info dicts (``pose``, ``obstacles``, optional ``nearby``;
            the leader's ``reference``).
        agents: The team's agent names, robot ``i`` first to last.
        index: ``agents[i] -> i``.
        leader: Index of the leader, whose ``reference`` is read.
        horizon: The DMPC horizon ``H`` (the reference needs ``H + 1`` poses).

    Returns:
        ``(poses, obstacles, reference, nearby)``: ``(N, 3)`` measured poses, per robot an
        ``(m_i, 2)`` array of obstacle-cell centres, the ``(H + 1, 3)`` reference and per
        robot the indices of the robots its sensor sees.

    Raises:
        ValueError: Naming the agent and the entry, before anything is solved: a missing or
            unknown agent, a pose that is not ``(3,)`` or not finite, obstacle cells that are
            not ``(m, 2)`` or not finite, a ``nearby`` name outside the team (or the robot
            itself), a reference too short or not finite.
    """
    rows = _agent_infos(infos, agents, index)
    poses = _read_poses(rows, agents)
    obstacles = []
    for agent, row in zip(agents, rows, strict=True):
        cells = _entry(row, agent, "obstacles")
        # Inline fast path for what the env gives (float64 (m, 2), usually m = 0); anything
        # else is converted, or refused naming what is wrong, by _read_obstacles.
        if not (
            type(cells) is np.ndarray
            and cells.dtype is _F64
            and cells.ndim == 2
            and cells.shape[1] == 2
            and (cells.size == 0 or math.isfinite(cells.sum()))
        ):
            cells = _read_obstacles(agent, cells)
        obstacles.append(cells)
    reference = _read_reference(
        agents[leader], _entry(rows[leader], agents[leader], "reference"), horizon
    )
    nearby = [
        _read_nearby(agent, i, row.get("nearby", ()), index)
        for i, (agent, row) in enumerate(zip(agents, rows, strict=True))
    ]
    return poses, obstacles, reference, nearby
