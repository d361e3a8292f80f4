"""The channel between robots: delayed, lossy (Gilbert-Elliott), seeded.

Everything a robot learns *from another robot* arrives through it: each control step every
robot sends one message — its measured pose and its last applied command — to each of its
topology neighbours (parent and children), and each directed link delivers it ``delay``
steps later unless the link loses it. A receiver keeps the latest message it got on each
link; the env hands out that pose (and, for the parent, its command) with its *age*, the
steps since it was sent (:mod:`vform_env.env`, *Communication*). What a range sensor sees
(the ``nearby`` robots) is not communication and does not pass through here.

Losses follow a two-state Gilbert-Elliott chain per link (receiver, neighbour slot): in the
*bad* state every message is lost, in the *good* state none. From good the link turns bad
with probability ``p = loss / burst``, from bad it recovers with ``r = (1 - loss) / burst``,
so the long-run loss rate is ``p / (p + r) = loss`` and a run of losses lasts
``1 / r = burst / (1 - loss)`` messages on average; ``burst = 1`` makes every message's
loss independent (``P(lost) = loss`` whatever came before). The chain starts in its
stationary distribution at the reset.

By default (``delay = 0``, ``loss = 0``) every message arrives at once: a robot holds its
neighbours' measurements of this very step, as before the channel existed (and nothing is
drawn). Controllers that send more than a pose (the DMPC sends its predicted horizon) read
their own messages by the ages the env hands out: the same links, the same losses.

The reset's message is everyone's (the robots start in formation, knowing each other's
start): at step 0 every link holds it, age 0. A link whose sender changes (robots failed and
the V re-formed) holds nothing until the new sender's first message arrives: age ``-1``,
pose zeros.

Draws come from the channel's own generator (the env seeds it from the reset seed), only
when ``loss > 0``: one ``(N, M)`` uniform draw at the reset (the chain's start) and one per
step, so the measurement noise is the same with and without a lossy channel, and the same
seed gives the same losses in every process.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["Channel", "deliver_at_once"]


@numba.njit(cache=True)
def deliver_at_once(owner, measured, commands, pose, command):
    """What every link of an ideal channel holds: its sender's message of now, into
    ``pose`` and ``command`` ``(N, M, 3)`` (zeros on an empty slot). Also the vector env's
    batched sensing (:mod:`vform_env.batched`), env by env."""
    n, m = owner.shape
    for i in range(n):
        for s in range(m):
            j = owner[i, s]
            for c in range(3):
                pose[i, s, c] = measured[j, c] if j >= 0 else 0.0
                command[i, s, c] = commands[j, c] if j >= 0 else 0.0


@numba.njit(cache=True)
def _deliver_at_once(owner, measured, commands, step, held_pose, held_command, held_step):
    """The ideal channel's step: every link holds what its sender sent now (zeros on an
    empty slot, whose held step is kept); returns fresh ``(pose, command, age)``. One
    compiled pass: at the env's size numpy's per-call cost, not arithmetic, dominates."""
    n, m = owner.shape
    pose = np.empty((n, m, 3))
    command = np.empty((n, m, 3))
    deliver_at_once(owner, measured, commands, pose, command)
    for i in range(n):
        for s in range(m):
            if owner[i, s] >= 0:
                held_step[i, s] = step
    held_pose[:] = pose
    held_command[:] = command
    return pose, command, np.zeros((n, m), dtype=np.int64)


class Channel:
    """Messages in flight and held, for ``N`` robots with ``M`` neighbour slots each.

    Args:
        num_robots: N.
        slots: M.
        delay: Steps a message takes to arrive (>= 0).
        loss: Long-run fraction of messages lost per link, in ``[0, 1]``.
        burst: Burst factor (>= 1; 1: independent losses).
    """

    def __init__(self, num_robots: int, slots: int, delay: int, loss: float, burst: float) -> None:
        self.delay, self.loss, self.burst = int(delay), float(loss), float(burst)
        self.ideal = self.delay == 0 and self.loss == 0.0
        n, m = num_robots, slots
        self._to_bad = self.loss / self.burst
        self._stay_bad = 1.0 - (1.0 - self.loss) / self.burst
        depth = self.delay + 1
        self._sent_pose = np.zeros((depth, n, 3))
        self._sent_command = np.zeros((depth, n, 3))
        self._lost = np.zeros((depth, n, m), dtype=bool)
        self._bad = np.zeros((n, m), dtype=bool)
        self._held_pose = np.zeros((n, m, 3))
        self._held_command = np.zeros((n, m, 3))
        self._held_step = np.zeros((n, m), dtype=np.int64)
        self._owner = np.full((n, m), -1, dtype=np.int64)

    def reset(
        self, slot_owner: np.ndarray, measured: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step 0: every link holds the reset message (``measured``, command zero); returns
        what :meth:`step` does."""
        self._owner = slot_owner.copy()
        self._sent_pose[:] = 0.0
        self._sent_command[:] = 0.0
        self._lost[:] = False
        self._sent_pose[0] = measured
        self._held_pose[:] = np.where((slot_owner >= 0)[..., None], measured[slot_owner], 0.0)
        self._held_command[:] = 0.0
        self._held_step[:] = np.where(slot_owner >= 0, 0, -1)
        if self.loss > 0.0:
            self._bad[:] = rng.random(self._bad.shape) < self.loss
        return (
            self._held_pose.copy(),
            self._held_command.copy(),
            np.zeros(slot_owner.shape, dtype=np.int64),
        )

    def use_storage(
        self, held_pose: np.ndarray, held_command: np.ndarray, held_step: np.ndarray
    ) -> None:
        """Keeps the held messages in the caller's ``(N, M, 3)``, ``(N, M, 3)`` and ``(N, M)``
        arrays from now on (their current values copied in): the vector env keeps every
        env's in rows of one batch array (:mod:`vform_env.batched`). Every later update is in
        place."""
        held_pose[:] = self._held_pose
        held_command[:] = self._held_command
        held_step[:] = self._held_step
        self._held_pose, self._held_command, self._held_step = held_pose, held_command, held_step

    def relink(self, slot_owner: np.ndarray) -> None:
        """The topology changed (a re-formed V): a slot whose sender changed holds nothing."""
        changed = slot_owner != self._owner
        self._held_pose[changed] = 0.0
        self._held_command[changed] = 0.0
        self._held_step[changed] = -1
        self._owner = slot_owner.copy()

    def step(
        self,
        step: int,
        measured: np.ndarray,
        commands: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sends this step's messages and delivers those due.

        Args:
            step: The control step now (>= 1).
            measured: ``(N, 3)`` what every robot measured of itself now.
            commands: ``(N, 3)`` every robot's last applied command.
            rng: The channel's generator.

        Returns:
            ``(poses (N, M, 3), commands (N, M, 3), age (N, M))``: fresh arrays of what
            each link holds now and the steps since it was sent (``-1``: nothing yet; empty
            slots: zeros).
        """
        owner = self._owner
        if self.ideal:
            # Everything arrives at once: the held message is the one just sent.
            return _deliver_at_once(
                owner,
                measured,
                commands,
                step,
                self._held_pose,
                self._held_command,
                self._held_step,
            )
        valid = owner >= 0
        depth = self.delay + 1
        now = step % depth
        self._sent_pose[now] = measured
        self._sent_command[now] = commands
        if self.loss > 0.0:
            u = rng.random(self._bad.shape)
            self._bad[:] = np.where(self._bad, u < self._stay_bad, u < self._to_bad)
            self._lost[now] = self._bad
        else:
            self._lost[now] = False
        sent = step - self.delay
        if sent >= 1:  # the reset's message (step 0) is already held
            due = sent % depth
            arrives = valid & ~self._lost[due]
            source = np.where(valid, owner, 0)
            self._held_pose[arrives] = self._sent_pose[due][source][arrives]
            self._held_command[arrives] = self._sent_command[due][source][arrives]
            self._held_step[arrives] = sent
        age = np.where(self._held_step >= 0, step - self._held_step, -1)
        age[~valid] = 0  # padding, like the empty slots' zero poses
        return self._held_pose.copy(), self._held_command.copy(), age
