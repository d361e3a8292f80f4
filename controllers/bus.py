"""The message bus of the DMPC team: predicted state sequences along the topology's edges.

Stored in arrays (a ring of the last ``history`` messages per sender, one held copy per
link) so that the compiled team step (:mod:`controllers.batch`) reads and publishes in
place, and the per-robot Python loop of :class:`controllers.dmpc.DMPCTeam` reads the same
messages through :meth:`MessageBus.receive`. The semantics are those of a list of messages
per sender: the latest published at or before a step, shifted by its age.
"""

from __future__ import annotations

import numpy as np

from vform_model.formation import Formation

__all__ = ["NO_STEP", "MessageBus", "shift_horizon"]

NO_STEP = -(2**62)  # the published step of an empty slot


def shift_horizon(sequence: np.ndarray) -> np.ndarray:
    """A sequence over the horizon one control step later: drop the first row, repeat the last.

    The receding-horizon shift of both things a robot carries between steps: its plan
    (``(H, 3)`` commands, the next warm start and the fallback) and a received prediction
    (``(H + 1, 3)`` states, aligned to the step it is read at).

    Returns:
        A new ``(n, m)`` array ``[sequence[1], ..., sequence[n-1], sequence[n-1]]``.
    """
    sequence = np.asarray(sequence, dtype=np.float64)
    if sequence.ndim != 2 or sequence.shape[0] < 1:
        raise ValueError(f"sequence must have shape (n, m) with n >= 1, got {sequence.shape}")
    return np.concatenate((sequence[1:], sequence[-1:]), axis=0)


class MessageBus:
    """Carries predicted state sequences along the topology's directed edges.

    A robot may only read what a robot it receives from (``adjacency[i, j] = 1``, or the
    reverse edge in ``"undirected"`` mode) has published; reading anything else is an error,
    so the controllers cannot cheat on the topology. Without ``age`` delivery is perfect:
    a receiver reads the latest message. With ``age`` (the env's channel) it reads the one
    the channel delivered: the latest published at or before ``step - age``.

    Storage (what :mod:`controllers.batch` reads and writes in place): per sender a ring of
    ``history`` slots (``sent_step`` ``(N, history)``, ``sent_states`` ``(N, history, rows,
    cols)``, ``sent_count``, ``sent_head`` the newest slot); per link ``e`` (receiver
    ``i``'s ``k``-th sender is link ``link_ptr[i] + k``, sender ``link_sender[e]``) the
    receiver's own copy of the latest message it read (``held_step``, ``held_states``),
    which outlives the sender's history.

    Args:
        formation: The topology.
        mode: ``"in"`` or ``"undirected"`` (see :meth:`Formation.neighbours`).
        history: Messages kept per sender (at least the channel's delay + 2; older ones a
            receiver has are in its own copy).
        rows: Rows of a message (``H + 1``); ``None``: taken from the first one published.
    """

    def __init__(
        self, formation: Formation, mode: str = "in", history: int = 2, rows: int | None = None
    ) -> None:
        n = formation.num_robots
        senders = [formation.neighbours(i, mode) for i in range(n)]
        self.formation, self.mode = formation, mode
        self._allowed = [set(s) for s in senders]
        self._history = max(2, int(history))
        self.link_ptr = np.zeros(n + 1, dtype=np.int64)
        self.link_ptr[1:] = np.cumsum([len(s) for s in senders])
        self.link_sender = np.array([j for s in senders for j in s], dtype=np.int64)
        self._link = {
            (i, j): int(self.link_ptr[i]) + k
            for i, s in enumerate(senders)
            for k, j in enumerate(s)
        }
        self.sent_count = np.zeros(n, dtype=np.int64)
        self.sent_head = np.full(n, self._history - 1, dtype=np.int64)
        self.sent_step = np.full((n, self._history), NO_STEP, dtype=np.int64)
        self.held_step = np.full(len(self.link_sender), NO_STEP, dtype=np.int64)
        self.sent_states = self.held_states = None
        # Held copies of pairs that are not links (message() allows any pair).
        self._held_extra: dict[tuple[int, int], tuple[int, np.ndarray]] = {}
        # The array object each sender last published from Python, returned as itself when
        # read unshifted; the compiled step clears it (it publishes copies only).
        self.latest_object: dict[int, tuple[int, np.ndarray]] = {}
        self.messages = 0
        if rows is not None:
            self._allocate((int(rows), 3))

    def _allocate(self, shape: tuple[int, int]) -> None:
        n, k = len(self.sent_count), self._history
        self.sent_states = np.zeros((n, k, *shape))
        self.held_states = np.zeros((len(self.link_sender), *shape))

    def clear(self) -> None:
        self.sent_count[:] = 0
        self.sent_head[:] = self._history - 1
        self.sent_step[:] = NO_STEP
        self.held_step[:] = NO_STEP
        self._held_extra.clear()
        self.latest_object.clear()
        self.messages = 0

    def publish(self, sender: int, step: int, states: np.ndarray) -> None:
        """Publishes ``sender``'s ``(H + 1, 3)`` predicted states computed at ``step``."""
        arr = np.asarray(states, dtype=np.float64)
        if self.sent_states is None:
            if arr.ndim != 2:
                raise ValueError(f"a message must have shape (rows, 3), got {arr.shape}")
            self._allocate(arr.shape)
        if arr.shape != self.sent_states.shape[2:]:
            raise ValueError(
                f"robot {sender}'s message has shape {arr.shape}, the bus carries "
                f"{self.sent_states.shape[2:]}"
            )
        slot = (int(self.sent_head[sender]) + 1) % self._history
        self.sent_step[sender, slot] = step
        self.sent_states[sender, slot] = arr
        self.sent_head[sender] = slot
        self.sent_count[sender] = min(int(self.sent_count[sender]) + 1, self._history)
        self.latest_object[sender] = (int(step), states)
        self.messages += 1

    def receive(
        self, receiver: int, sender: int, step: int, age: int | None = None
    ) -> np.ndarray | None:
        """``sender``'s prediction aligned to ``step`` (``None`` when there is none).

        Without ``age``, the latest one; with it, the latest published at or before
        ``step - age`` (``age < 0``: nothing has arrived). A prediction published ``k``
        steps earlier is shifted ``k`` times (at most ``len(states) - 1``: by then every row
        is the last one, so a sender silent for thousands of steps costs no more than one
        silent for a horizon).
        """
        if sender not in self._allowed[receiver]:
            raise ValueError(f"robot {receiver} does not receive from robot {sender}")
        message = self.message(receiver, sender, step, age)
        if message is None:
            return None
        published, states = message
        shifts = max(0, min(step - published, len(states) - 1))
        if shifts == 0:
            return states
        rows = np.minimum(np.arange(len(states)) + shifts, len(states) - 1)
        return states[rows]  # the same rows as `shifts` calls of shift_horizon

    def remapped(self, formation: Formation, mode: str, where: dict[int, int]) -> MessageBus:
        """A bus for a re-formed team that keeps what this one carried: ``where`` maps each
        surviving robot's index here to its index there; held copies are kept for the links
        the new topology still has."""
        bus = MessageBus(formation, mode, self._history)
        if self.sent_states is not None:
            bus._allocate(self.sent_states.shape[2:])
            old, new = np.array(list(where), dtype=np.int64), np.array(list(where.values()))
            for name in ("sent_count", "sent_head", "sent_step", "sent_states"):
                getattr(bus, name)[new] = getattr(self, name)[old]
            for (receiver, sender), link in self._link.items():
                pair = (where.get(receiver), where.get(sender))
                if pair in bus._link:
                    bus.held_step[bus._link[pair]] = self.held_step[link]
                    bus.held_states[bus._link[pair]] = self.held_states[link]
        for sender, latest in self.latest_object.items():
            if sender in where:
                bus.latest_object[where[sender]] = latest
        for (receiver, sender), held in self._held_extra.items():
            if receiver in where and sender in where:
                pair = (where[receiver], where[sender])
                if pair[1] in bus._allowed[pair[0]]:
                    bus.held_step[bus._link[pair]] = held[0]
                    bus.held_states[bus._link[pair]] = held[1]
        bus.messages = self.messages
        return bus

    def _slot_states(self, sender: int, slot: int) -> np.ndarray:
        """The message in ``sender``'s ring ``slot``: the published object itself when it is
        the one last published from Python, else a copy (the ring is overwritten)."""
        published = int(self.sent_step[sender, slot])
        latest = self.latest_object.get(sender)
        if latest is not None and latest[0] == published and slot == self.sent_head[sender]:
            return latest[1]
        return self.sent_states[sender, slot].copy()

    def message(
        self, receiver: int, sender: int, step: int, age: int | None = None
    ) -> tuple[int, np.ndarray] | None:
        """``(published step, states)`` of the message ``receiver`` holds from ``sender``."""
        count = int(self.sent_count[sender])
        head = int(self.sent_head[sender])
        if age is None:
            return (
                (int(self.sent_step[sender, head]), self._slot_states(sender, head))
                if count
                else None
            )
        if age < 0:
            return None
        newest = step - age
        # The latest published at or before `newest`: from the sender's recent messages, or
        # the receiver's own copy once the sender's history has moved on.
        link = self._link.get((receiver, sender))
        if link is None:
            held = self._held_extra.get((receiver, sender))
        else:
            held_step = int(self.held_step[link])
            held = None if held_step == NO_STEP else (held_step, None)
        best = held if held is not None and held[0] <= newest else None
        chosen = None
        for k in range(count):
            slot = (head - k) % self._history
            published = int(self.sent_step[sender, slot])
            if published <= newest:
                if best is None or published > best[0]:
                    chosen = slot
                break
        if chosen is not None:
            best = (int(self.sent_step[sender, chosen]), self._slot_states(sender, chosen))
            if link is None:
                self._held_extra[(receiver, sender)] = best
            else:
                self.held_step[link] = best[0]
                self.held_states[link] = best[1]
            return best
        if best is None:
            return None
        if link is None:
            return best
        return best[0], self.held_states[link].copy()
