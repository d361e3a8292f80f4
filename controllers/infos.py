"""Reading and checking what :class:`controllers.policy.DMPCPolicy` takes from ``infos``.

The policy runs every control period for every robot, so the checks are arranged to cost
almost nothing when the input is good: the poses are stacked and checked as one array,
each robot's obstacle cells get a shape test, the mask's selection and one reduction, its
nearby robots a selection and three comparisons, and only when something is wrong does a
slower pass find the robot and the value to name in the error. Measured on the paper
scenario: about 19 us per cycle for five robots (11 us with the v0 layout's unpadded lists
of names and cells; the masks' selections are most of the difference), against a ~400 us
cycle.

From :data:`STACK_FROM` robots on, each entry is first read for all robots at once: the
per-robot arrays stacked into one, checked with one reduction, and handed on packed
(:mod:`controllers.packed`, which :mod:`controllers.batch` solves on without unpacking).
Anything unusual there (a missing entry, another dtype or shape, a bad value) sends the
reading to the per-robot pass, which gives the same result or names what is wrong.

The infos are the env's fixed layout (:mod:`vform_env.env`): obstacle cells padded to
``(O, 2)`` with an ``obstacle_mask``, nearby robots as indices (``env.possible_agents``
order) with a ``nearby_mask``. Only the rows a mask marks are read: padding may hold
anything.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from controllers.packed import stacked_ages, stacked_moving, stacked_nearby, stacked_obstacles

__all__ = ["PolicyInputs", "read_ages", "read_infos", "read_moving"]

# From this many robots on, the env's per-robot arrays are read stacked, all robots at once
# (controllers.packed): at 1,001 robots ~2 ms instead of ~20 ms per cycle for read_infos and
# read_ages together; below it the per-robot pass is cheaper (its fixed cost is smaller).
STACK_FROM = 16
PolicyInputs = tuple[np.ndarray, list[np.ndarray], np.ndarray, list[list[int]]]
_F64, _I64, _BOOL = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_)
_ABSENT = object()  # an entry not given (``None`` given is an error, not an absence)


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


def _as_mask(agent: str, key: str, value, length: int, of: str) -> np.ndarray:
    """A ``(length,)`` bool mask from booleans or 0 / 1 numbers, else an error naming it."""
    mask = value if isinstance(value, np.ndarray) else _as_float(agent, key, value)
    if mask.shape != (length,):
        given = "" if isinstance(value, np.ndarray) else f" ({type(value).__name__})"
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}][{key!r}] must have shape ({length},) (one flag per "
            f"{of}), got {mask.shape}{given}"
        )
    if mask.dtype == np.bool_:
        return mask
    if mask.dtype.kind not in "iuf":
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}][{key!r}] must hold booleans or 0 / 1, got dtype "
            f"{mask.dtype}"
        )
    bad = np.flatnonzero((mask != 0) & (mask != 1))
    if len(bad):
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}][{key!r}] must hold booleans or 0 / 1, got "
            f"{mask[bad[0]]} at index {bad[0]}"
        )
    return mask != 0


def _read_obstacles(agent: str, value, mask) -> np.ndarray:
    cells = _as_float(agent, "obstacles", value)
    if cells.ndim != 2 or cells.shape[1] != 2:
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}]['obstacles'] must have shape (O, 2) (cell centres, "
            f"padded), got {cells.shape}"
        )
    flags = _as_mask(agent, "obstacle_mask", mask, len(cells), "row of 'obstacles'")
    valid = cells[flags]
    if valid.size and not _all_finite(valid):
        shown = np.where(flags[:, None], cells, 0.0)  # name the row in the padded array
        raise ValueError(
            f"DMPCPolicy: infos[{agent!r}]['obstacles'] holds a non-finite cell centre under "
            f"obstacle_mask: {_first_bad(shown)}"
        )
    return valid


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


def _as_index(agent: str, value) -> np.ndarray:
    """A ``(K,)`` int64 array of robot indices, else an error naming what it is."""
    try:
        index = value if isinstance(value, np.ndarray) else np.asarray(value)
    except (TypeError, ValueError) as exc:
        index = None
        problem = f"({exc})"
    if index is not None and index.ndim == 1 and index.dtype.kind in "iu":
        return index.astype(np.int64, copy=False)
    if index is not None:
        problem = f"{type(value).__name__} of dtype {index.dtype}, shape {index.shape}"
    raise ValueError(
        f"DMPCPolicy: infos[{agent!r}]['nearby_index'] must be a (K,) array of robot indices "
        f"(integers, env.possible_agents order), got {problem}"
    )


def _read_nearby(agent: str, i: int, row: Mapping, n: int) -> list[int]:
    """The robots ``row``'s range sensor reports: ``nearby_index`` where ``nearby_mask``."""
    value = row.get("nearby_index", _ABSENT)
    flags = row.get("nearby_mask", _ABSENT)
    # The env's int64 index and bool mask: test that first.
    if (
        type(value) is np.ndarray
        and type(flags) is np.ndarray
        and value.dtype is _I64
        and flags.dtype is _BOOL
        and value.ndim == 1
        and flags.shape == value.shape
    ):
        out = value[flags].tolist()
        if not out or (min(out) >= 0 and max(out) < n and i not in out):
            return out
        return _check_nearby(agent, i, value, flags, n)
    if value is _ABSENT:
        if "nearby" in row or flags is not _ABSENT:
            what = "'nearby' (names, the v0 layout)" if "nearby" in row else "'nearby_mask'"
            raise ValueError(
                f"DMPCPolicy: infos[{agent!r}] has {what} but no 'nearby_index': give the "
                "robots' indices (env.possible_agents order) and a 'nearby_mask'"
            )
        return []
    value = _as_index(agent, value)
    flags = (
        value >= 0
        if flags is _ABSENT
        else _as_mask(agent, "nearby_mask", flags, len(value), "slot of 'nearby_index'")
    )
    return _check_nearby(agent, i, value, flags, n)


def _check_nearby(agent: str, i: int, value: np.ndarray, flags: np.ndarray, n: int) -> list[int]:
    """``value[flags]`` as a list, once every robot index in it is checked."""
    for k in np.flatnonzero(flags).tolist():
        j = int(value[k])
        if j < 0:
            raise ValueError(
                f"DMPCPolicy: infos[{agent!r}]['nearby_mask'] marks slot {k}, but "
                f"nearby_index there is {j} (padding)"
            )
        if j >= n:
            raise ValueError(
                f"DMPCPolicy: infos[{agent!r}]['nearby_index'] holds {j} at slot {k}, which "
                f"is not a robot index of the team (0 .. {n - 1})"
            )
        if j == i:
            raise ValueError(
                f"DMPCPolicy: infos[{agent!r}]['nearby_index'] lists the robot itself ({i}) "
                f"at slot {k}"
            )
    return value[flags].tolist()


def read_infos(
    infos: Mapping,
    agents: Sequence[str],
    index: Mapping[str, int],
    leader: int,
    horizon: int,
    indices: Sequence[int] | None = None,
    num_indices: int | None = None,
) -> PolicyInputs:
    """Everything one DMPC cycle needs from ``infos``, checked.

    Args:
        infos: The env's per-agent info dicts (:mod:`vform_env.env`'s layout): ``pose``,
            ``obstacles`` with ``obstacle_mask``, optionally ``nearby_index`` with
            ``nearby_mask`` (robot indices, in ``agents`` order); the leader's ``reference``.
        agents: The team's agent names, robot ``i`` first to last.
        index: ``agents[i] -> i``.
        leader: Index of the leader, whose ``reference`` is read.
        horizon: The DMPC horizon ``H`` (the reference needs ``H + 1`` poses).
        indices: Each agent's robot index in ``nearby_index`` terms (``None``: ``i``); after
            failures the team is a subset of the env's robots.
        num_indices: How many robot indices there are (``None``: ``len(agents)``).

    Returns:
        ``(poses, obstacles, reference, nearby)``: ``(N, 3)`` measured poses, per robot an
        ``(m_i, 2)`` array of the obstacle-cell centres its mask marks (in their order), the
        ``(H + 1, 3)`` reference and per robot the indices of the robots its sensor sees.

    Raises:
        ValueError: Naming the agent and the entry, before anything is solved: a missing or
            unknown agent, a pose that is not ``(3,)`` or not finite, obstacle cells that are
            not ``(O, 2)`` or, where masked in, not finite, a mask of the wrong shape or not
            0 / 1, a ``nearby_index`` that is not integers, outside the team or the robot
            itself where masked in (or masked in on padding), a reference too short or not
            finite.
    """
    rows = _agent_infos(infos, agents, index)
    poses = _read_poses(rows, agents)
    n = len(agents) if num_indices is None else num_indices
    own = range(len(agents)) if indices is None else indices
    obstacles = stacked_obstacles(rows) if len(rows) >= STACK_FROM else None
    if obstacles is not None:
        reference = _read_reference(
            agents[leader], _entry(rows[leader], agents[leader], "reference"), horizon
        )
        nearby = stacked_nearby(rows, own, n)
        if nearby is None:
            nearby = [
                _read_nearby(agent, i, row, n)
                for i, agent, row in zip(own, agents, rows, strict=True)
            ]
        return poses, obstacles, reference, nearby
    obstacles = []
    for agent, row in zip(agents, rows, strict=True):
        cells, mask = _entry(row, agent, "obstacles"), _entry(row, agent, "obstacle_mask")
        # Inline fast path for what the env gives (float64 (O, 2) and a bool (O,) mask);
        # anything else is converted, or refused naming what is wrong, by _read_obstacles.
        if (
            type(cells) is np.ndarray
            and cells.dtype is _F64
            and cells.ndim == 2
            and cells.shape[1] == 2
            and type(mask) is np.ndarray
            and mask.dtype == np.bool_
            and mask.shape == cells.shape[:1]
        ):
            valid = cells[mask]
            # One reduction; the exact test (and the error) only when the sum is not finite.
            if valid.size and not math.isfinite(valid.sum()):
                valid = _read_obstacles(agent, cells, mask)
            cells = valid
        else:
            cells = _read_obstacles(agent, cells, mask)
        obstacles.append(cells)
    reference = _read_reference(
        agents[leader], _entry(rows[leader], agents[leader], "reference"), horizon
    )
    nearby = [
        _read_nearby(agent, i, row, n) for i, agent, row in zip(own, agents, rows, strict=True)
    ]
    return poses, obstacles, reference, nearby


def read_ages(rows: list, agents: Sequence[str], local: Mapping[int, int]) -> list[dict[int, int]]:
    """Per robot, ``{neighbour: age}`` of the latest message its channel delivered from each
    topology neighbour: ``neighbour_age`` where ``neighbour_mask``, neighbours named by
    ``neighbour_index`` (env indices, mapped to the team's by ``local``; ``-1``: nothing
    received yet).

    Returns:
        A :class:`controllers.packed.LinkAges` (a sequence of those dicts) when the rows are
        the env's layout, else a list of them.

    Raises:
        ValueError: Naming the agent, when the entries are missing or malformed.
    """
    stacked = stacked_ages(rows, local) if len(rows) >= STACK_FROM else None
    if stacked is not None:
        return stacked
    out = []
    for agent, row in zip(agents, rows, strict=True):
        index = np.asarray(_entry(row, agent, "neighbour_index"))
        age = np.asarray(_entry(row, agent, "neighbour_age"))
        mask = _as_mask(
            agent, "neighbour_mask", _entry(row, agent, "neighbour_mask"), len(index), "slot"
        )
        if index.dtype.kind not in "iu" or age.dtype.kind not in "iu" or age.shape != index.shape:
            raise ValueError(
                f"DMPCPolicy: infos[{agent!r}]['neighbour_index'] and ['neighbour_age'] must be "
                f"integer arrays of one shape, got {index.dtype} {index.shape} and {age.dtype} "
                f"{age.shape}"
            )
        out.append(
            {
                local[int(j)]: int(a)
                for j, a, m in zip(index.tolist(), age.tolist(), mask.tolist(), strict=True)
                if m and int(j) in local
            }
        )
    return out


def read_moving(
    rows: list, agents: Sequence[str]
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """Per robot, the moving obstacles it senses: ``(positions (q, 2), velocities (q, 2),
    radii (q,))`` where ``moving_mask``; ``None`` when no robot senses any (or the infos have
    no ``moving_*`` entries).

    Returns:
        A :class:`controllers.packed.Moving` (a sequence of those triples) when the rows are
        the env's layout, a list of them otherwise, or ``None``.

    Raises:
        ValueError: Naming the agent, when a sensed entry is malformed or not finite.
    """
    stacked = stacked_moving(rows)
    if stacked is not None:
        return stacked or None
    masks = [row.get("moving_mask") for row in rows]
    if all(m is None or not np.any(m) for m in masks):
        return None
    out = []
    for agent, row, mask in zip(agents, rows, masks, strict=True):
        if mask is None:
            out.append((np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)))
            continue
        position = _as_float(agent, "moving_position", _entry(row, agent, "moving_position"))
        flags = _as_mask(agent, "moving_mask", mask, len(position), "row of 'moving_position'")
        velocity = _as_float(agent, "moving_velocity", _entry(row, agent, "moving_velocity"))
        radius = _as_float(agent, "moving_radius", _entry(row, agent, "moving_radius"))
        p = len(flags)
        for key, value, shape in (
            ("moving_position", position, (p, 2)),
            ("moving_velocity", velocity, (p, 2)),
            ("moving_radius", radius, (p,)),
        ):
            if value.shape != shape:
                raise ValueError(
                    f"DMPCPolicy: infos[{agent!r}][{key!r}] must have shape {shape}, got "
                    f"{value.shape}"
                )
            if not _all_finite(value[flags]):
                raise ValueError(f"DMPCPolicy: infos[{agent!r}][{key!r}] is not finite")
        if np.any(radius[flags] <= 0):
            raise ValueError(f"DMPCPolicy: infos[{agent!r}]['moving_radius'] must be > 0")
        out.append((position[flags], velocity[flags], radius[flags]))
    return out
