"""Checking the actions handed to :meth:`vform_env.env.VFormationEnv.step`, and the seed and
options handed to ``reset``.

What is accepted and refused is documented in :mod:`vform_env.env` (section *Actions*). This
runs every step, so the common cases, plain numeric numpy arrays or lists of Python floats,
cost one type look per agent (and element) and one conversion; only other inputs, or bad
ones, are looked at agent by agent, which is also what lets every error name the agent and
say what is wrong.
"""

from __future__ import annotations

import numbers
import reprlib
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["MAX_SEED", "RESET_OPTIONS", "action_matrix", "check_reset_arguments", "check_seed"]

MAX_SEED = 2**63 - 1
"""The largest seed ``reset`` takes (seeds are ints in ``[0, MAX_SEED]``: an int64)."""
RESET_OPTIONS = ("start_time",)
"""The keys ``reset(options=...)`` knows."""
# PettingZoo's api_test and parallel_api_test reset with options={"options": 1} to see that
# options pass through: that key alone is accepted, and means nothing.
_PROBE_OPTION = "options"

# Array dtypes taken without a per-agent look: floats up to float64 and every integer type
# (a float128 could overflow the cast to float64; bool, complex, object and strings are
# refused by the per-agent check).
_UNCHECKED_DTYPE_CHARS = frozenset("efdbhilqpBHILQP")


def action_matrix(
    actions: Any, agents: Sequence[str], agent_set: frozenset[str], live: Sequence[str]
) -> np.ndarray:
    """The ``(N, 3)`` float64 commands in ``agents`` order, before clipping.

    Args:
        actions: What ``step()`` was given: a dict of agent name -> action.
        agents: Every agent, in order (the rows of the result).
        agent_set: ``agents`` as a set.
        live: The agents of the running episode, for the error message.

    Raises:
        ValueError: Not a dict, an unknown or a missing agent, or an action that is not
            three finite real numbers representable as float64; the message names the agent.
    """
    if not isinstance(actions, dict):
        raise ValueError(f"actions must be a dict of agent name -> action, got {type(actions)!r}")
    if actions.keys() != agent_set:
        unknown = sorted(set(actions) - agent_set, key=str)
        missing = sorted(agent_set - set(actions))
        parts = []
        if unknown:
            parts.append(f"unknown agent(s) {unknown}")
        if missing:
            parts.append(f"missing action(s) for {missing}")
        raise ValueError("; ".join(parts) + f" (agents: {list(live)})")
    values = [actions[a] for a in agents]
    for value in values:
        if type(value) is np.ndarray:  # checked inline: this loop runs every step
            if value.dtype.char not in _UNCHECKED_DTYPE_CHARS:
                break
        elif not _plain_sequence(value):
            break
    else:
        try:
            commands = np.array(values, dtype=float)
        except (ValueError, OverflowError):  # ragged, or an int beyond float64: see below
            commands = None
        # isfinite, not a sum: 1e308 + 1e308 overflows to inf although both are finite.
        if (
            commands is not None
            and commands.shape == (len(values), 3)
            and np.isfinite(commands).all()
        ):
            return commands
    return np.stack([_action_row(a, v) for a, v in zip(agents, values, strict=True)])


def _plain_sequence(value: Any) -> bool:
    """Whether ``value`` is a list / tuple of exact ``float`` / ``int`` only, which can go to
    the one conversion unchecked (``type(True) is bool``: booleans are not let through)."""
    if type(value) is list or type(value) is tuple:
        return all(type(x) is float or type(x) is int for x in value)
    return False


def _describe(value: Any) -> str:
    """A short description of a bad action value for an error message (one line)."""
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype}"
    return f"{type(value).__name__} {reprlib.repr(value)}"


def _finite_row(agent: str, array: np.ndarray) -> np.ndarray:
    """``array`` (shape ``(3,)``, real dtype) as float64, refusing NaN, inf and overflow."""
    if array.dtype.itemsize > 8 and array.dtype.kind == "f":
        with np.errstate(over="ignore"):  # a float128 beyond float64's range becomes inf
            row = array.astype(float)
    else:
        row = array.astype(float)
    if np.isfinite(row).all():
        return row
    if np.isfinite(array).all():
        shown = np.array2string(array, separator=", ")
        raise ValueError(f"{agent}: action {shown} is too large for a float")
    raise ValueError(f"{agent}: action contains NaN or inf: {array.tolist()}")


def _sequence_row(agent: str, value: list | tuple) -> np.ndarray:
    """A list or tuple action: three real numbers, ``bool`` excluded."""
    if len(value) != 3 or any(isinstance(x, list | tuple | np.ndarray) for x in value):
        try:
            shape = str(np.shape(value))
        except ValueError:
            shape = "a ragged nested sequence"
        raise ValueError(f"{agent}: action must have shape (3,), got {shape}")
    row = np.empty(3)
    for i, x in enumerate(value):
        # True is an int to Python, but as a velocity it is a mistake, not 1.0.
        if isinstance(x, bool | np.bool_) or not isinstance(x, numbers.Real):
            raise ValueError(f"{agent}: action is not numeric: element {i} is {_describe(x)}")
        try:
            row[i] = float(x)
        except OverflowError:  # a Python int beyond float64's range
            raise ValueError(
                f"{agent}: action element {i} ({reprlib.repr(x)}) is too large for a float"
            ) from None
        if isinstance(x, np.floating) and np.isfinite(x) and not np.isfinite(row[i]):
            raise ValueError(f"{agent}: action element {i} ({x!r}) is too large for a float")
    return _finite_row(agent, row)


def _action_row(agent: str, value: Any) -> np.ndarray:
    """One agent's action as a float64 ``(3,)`` row, or a ``ValueError`` naming what is wrong."""
    if isinstance(value, np.ma.MaskedArray):
        raise ValueError(
            f"{agent}: action is a masked array, whose mask would be ignored; "
            "pass plain numbers (e.g. np.ma.filled(action, 0.0))"
        )
    if isinstance(value, list | tuple):
        return _sequence_row(agent, value)
    try:
        array = np.asarray(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{agent}: action is not numeric ({exc})") from None
    if array.dtype.kind not in "fiu":
        raise ValueError(f"{agent}: action is not numeric: got {_describe(value)}")
    if array.shape != (3,):
        raise ValueError(f"{agent}: action must have shape (3,), got {array.shape}")
    return _finite_row(agent, array)


def check_seed(seed: Any, what: str = "reset(seed=...)") -> int | None:
    """``seed`` as an int, or ``None``: an int in ``[0, MAX_SEED]`` (numpy's integers
    included), never a bool, a float, a string or a sequence.

    Raises:
        ValueError: Naming ``what`` and the seed.
    """
    if seed is None:
        return None
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, numbers.Integral):
        raise ValueError(
            f"{what}: a seed is an int in [0, 2**63 - 1] or None, got {_describe(seed)}"
        )
    if not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"{what}: seed {int(seed)} is out of range [0, 2**63 - 1]")
    return int(seed)


def check_reset_arguments(seed: Any, options: Any, duration: float) -> float | None:
    """Checks ``reset``'s ``seed`` (:func:`check_seed`) and ``options`` (``None`` or a dict of
    :data:`RESET_OPTIONS`); returns the ``start_time`` asked for, or ``None``.

    Raises:
        ValueError: A bad seed, options that are not a dict, an unknown key (named), or a
            ``start_time`` that is not a finite number in ``[0, duration)``.
    """
    check_seed(seed)
    if options is None:
        return None
    if not isinstance(options, dict):
        raise ValueError(f"reset options must be a dict or None, got {_describe(options)}")
    known = (*RESET_OPTIONS, _PROBE_OPTION)
    unknown = sorted((repr(k) for k in options if k not in known), key=str)
    if unknown:
        raise ValueError(
            f"reset options: unknown key {unknown[0]} (known: {', '.join(RESET_OPTIONS)})"
        )
    start = options.get("start_time")
    if start is None:
        return None
    if (
        isinstance(start, bool | np.bool_)
        or not isinstance(start, numbers.Real)
        or not (np.isfinite(start) and 0 <= start < duration)
    ):
        raise ValueError(
            f"reset options start_time must be a number in [0, {duration:g}) s (the "
            f"reference's duration), got {_describe(start)}"
        )
    return float(start)
