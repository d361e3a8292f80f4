"""Robot failures: when which robot stops or leaves, and the schedule the env follows.

``failures=("robot_1@40.0:stop", "robot_2@90.0:remove")`` (an env option; one string with
commas works too): at the end of the first step whose time reaches ``T`` the robot fails.

* ``stop`` freezes it where it is: an immovable obstacle (a pymunk kinematic body at rest,
  :mod:`vform_env.world`) the others must avoid and can collide with; their range sensors
  still see it;
* ``remove`` takes it out of the world (no contact, no sensing).

The failed agent terminates (``terminations`` True at that step, then it leaves
``env.agents``; an action still sent for it is ignored), and the others re-form the V of
``N - 1`` (:func:`vform_model.formation.reform`: order kept along the V, same spacing and
angle, the leader replaced by the lowest-layer survivor, the left one on a tie). Their
infos' ``parent``, ``layer``, ``offset``, ``formation_offset`` and ``neighbour_*`` describe
the new V from that step on, and the channel's links follow it (:mod:`vform_env.channel`).
Shapes do not change (the neighbour slots stay ``M``). Termination at the goal is then
judged on the survivors. ``env.failed_at`` is the step each robot failed at (``-1``: never).

The DMPC learns of a failure as any policy does, from the agents its infos hold, and applies
the same rule (:class:`controllers.policy.DMPCPolicy`).
"""

from __future__ import annotations

from vform_env.config import parse_failure

__all__ = ["FailureSchedule"]


class FailureSchedule:
    """The failures of an env's config, checked against its V, handed out as they fall due.

    Args:
        entries: ``EnvConfig.failures``.
        num_robots: N.

    Raises:
        ValueError: An entry names a robot the V does not have, or so many fail that fewer
            than two would remain.
    """

    def __init__(self, entries: tuple[str, ...], num_robots: int) -> None:
        n = num_robots
        failures = [parse_failure(entry) for entry in entries]
        for (robot, _, _), entry in zip(failures, entries, strict=True):
            if robot >= n:
                raise ValueError(f"failures entry {entry!r}: there is no robot_{robot} (N = {n})")
        if len(failures) > n - 2:
            raise ValueError(
                f"failures: {len(failures)} of {n} robots fail, which leaves no V (at least two "
                "must remain)"
            )
        # In time order, ties by robot: the order they fail in within one step.
        self._all = tuple(sorted(failures, key=lambda f: (f[1], f[0])))
        self._pending = list(self._all)

    def reset(self) -> None:
        self._pending = list(self._all)

    def __bool__(self) -> bool:
        """Whether a failure is still to come in this episode."""
        return bool(self._pending)

    def due(self, time: float) -> list[tuple[int, str]]:
        """``(robot, mode)`` of the failures whose time is ``<= time`` [s] not yet handed out."""
        out = []
        while self._pending and self._pending[0][1] <= time + 1e-9:
            robot, _, mode = self._pending.pop(0)
            out.append((robot, mode))
        return out
