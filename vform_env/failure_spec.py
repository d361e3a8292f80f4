"""Robot failures as a setting spells them: ``"robot_I@T:MODE"`` (``EnvConfig.failures``),
checked for their form here and against the V by the env."""

from __future__ import annotations

import math
import re
from typing import Any

from vform_model.validation import shown

__all__ = ["FAILURE_MODES", "failure_strings", "parse_failure"]

# ASCII digits only: a Unicode digit (robot_١) would read as a number to int() and float().
_FAILURE = re.compile(r"^(robot_[0-9]+)@([0-9.eE+-]+):([a-z_]+)$")
FAILURE_MODES = ("stop", "remove")


def failure_strings(value: Any) -> tuple[str, ...]:
    """``failures`` as a tuple of ``"robot_I@T:MODE"`` strings, each checked for its form.

    Accepts a tuple or list of strings, or one string of them separated by commas.

    Raises:
        ValueError: Naming the entry at fault.
    """
    if isinstance(value, str):
        parts = value.split(",")
        if value.strip() and any(not part.strip() for part in parts):
            raise ValueError(
                f"failures {shown(value)}: an empty entry (a trailing or doubled comma)"
            )
        value = [part for part in parts if part.strip()]
    if not isinstance(value, list | tuple):
        raise ValueError(f"failures must be a list of 'robot_I@T:MODE' strings, got {shown(value)}")
    out = []
    for entry in value:
        text = entry.strip() if isinstance(entry, str) else entry
        match = _FAILURE.match(text) if isinstance(text, str) else None
        if match is None:
            raise ValueError(
                f"failures entry {shown(entry)} must be 'robot_I@T:MODE', e.g. 'robot_1@40.0:stop'"
            )
        agent, time, mode = match.groups()
        try:
            seconds = float(time)
        except ValueError:
            seconds = math.nan
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(
                f"failures entry {text!r}: time must be a number >= 0 [s], got {time!r}"
            )
        if mode not in FAILURE_MODES:
            raise ValueError(
                f"failures entry {text!r}: mode must be one of {', '.join(FAILURE_MODES)}, "
                f"got {mode!r}"
            )
        out.append(text)
    agents = [entry.split("@")[0] for entry in out]
    twice = sorted({a for a in agents if agents.count(a) > 1})
    if twice:
        raise ValueError(f"failures: {twice[0]} fails more than once")
    return tuple(out)


def parse_failure(entry: str) -> tuple[int, float, str]:
    """``(robot index, time [s], mode)`` of a checked ``"robot_I@T:MODE"`` string."""
    agent, rest = entry.split("@")
    time, mode = rest.split(":")
    return int(agent[len("robot_") :]), float(time), mode
