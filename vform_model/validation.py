"""Checks of configuration values, one definition for every config of vform.

Each config (``EnvConfig``, ``DMPCConfig``, ``FormationSpec``, ``Scenario``, the map
loaders) validates its fields at construction with these predicates and :func:`require`,
so every invalid value fails with the same kind of one-line ``ValueError``: the field's
name, what it must be, and the value given (cut to one short line).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = ["check_keys", "is_int", "is_real", "require", "shown"]


def is_int(value: Any) -> bool:
    """An ``int`` or numpy integer (``bool`` excluded: ``True`` for a count is a typo)."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def is_real(value: Any) -> bool:
    """A finite int or float (``bool`` excluded; an int beyond float range is not finite)."""
    if isinstance(value, bool | np.bool_) or not isinstance(
        value, int | float | np.integer | np.floating
    ):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # a Python int beyond float range
        return False


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, so that a 400-digit int stays one line."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def require(name: str, ok: bool, requirement: str, value: Any) -> None:
    """Raises ``ValueError("NAME must be REQUIREMENT, got VALUE")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {requirement}, got {shown(value)}")


def check_keys(what: str, valid: Iterable[str], given: Iterable[str]) -> None:
    """Refuses keys that are not fields: ``unknown WHAT(s) [...]; valid: ...``."""
    valid = list(valid)
    # Keys of a parsed file may be of mixed types ({1: .., "a": ..}): ordered by their text.
    unknown = sorted(set(given) - set(valid), key=repr)
    if unknown:
        raise ValueError(f"unknown {what}(s) {unknown}; valid: {', '.join(valid)}")
