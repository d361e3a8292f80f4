"""Checks of configuration values, one definition for every config of vform.

Each config (``EnvConfig``, ``DMPCConfig``, ``FormationSpec``, ``Scenario``, the map
loaders) validates its fields at construction with these predicates and :func:`require`,
so every invalid value fails with the same kind of one-line ``ValueError``: the field's
name, what it must be, and the value given (cut to one short line).

A config whose fields carry their own check (``EnvConfig``) declares each with
:func:`option`: the default, the doc (its unit in brackets), a :class:`Check` and whether it
scales with the length scale, side by side; :func:`options_of` and :func:`check_options`
read them back, so no list of field names is kept by hand.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import textwrap
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Check",
    "check_keys",
    "check_options",
    "flag",
    "int_in",
    "is_int",
    "is_real",
    "non_negative",
    "one_of",
    "option",
    "optional_int",
    "options_doc",
    "options_of",
    "positive",
    "probability",
    "require",
    "scaled_fields",
    "shown",
]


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
    """Refuses keys that are not fields: ``unknown WHAT 'comm_los' (did you mean
    'comm_loss'?)`` for one key close to a field, else ``unknown WHAT(s) [...]; valid: ...``."""
    valid = list(valid)
    # Keys of a parsed file may be of mixed types ({1: .., "a": ..}): ordered by their text.
    unknown = sorted(set(given) - set(valid), key=repr)
    if len(unknown) == 1 and isinstance(unknown[0], str):
        close = difflib.get_close_matches(unknown[0], valid, n=1)
        if close:
            raise ValueError(f"unknown {what} {unknown[0]!r} (did you mean {close[0]!r}?)")
    if unknown:
        raise ValueError(f"unknown {what}(s) {unknown}; valid: {', '.join(valid)}")


@dataclass(frozen=True)
class Check:
    """A field's check: ``test(value)`` must hold, else ``NAME must be EXPECTED, got V``."""

    test: Callable[[Any], bool]
    expected: str

    def __call__(self, name: str, value: Any) -> None:
        require(name, bool(self.test(value)), self.expected, value)


def positive(optional: bool = False) -> Check:
    """Finite and > 0 (``optional``: or ``None``, the scenario's)."""
    if optional:
        return Check(lambda v: v is None or (is_real(v) and v > 0), "None or > 0")
    return Check(lambda v: is_real(v) and v > 0, "finite and > 0")


def non_negative() -> Check:
    """Finite and >= 0."""
    return Check(lambda v: is_real(v) and v >= 0, "finite and >= 0")


def int_in(low: int, high: int) -> Check:
    """An int in ``[low, high]``."""
    return Check(lambda v: is_int(v) and low <= v <= high, f"an int in [{low}, {high}]")


def optional_int(low: int, high: float) -> Check:
    """``None`` or an int in ``[low, high]`` (``high`` may be ``inf``)."""
    bounds = f">= {low}" if high == math.inf else f"in [{low}, {high}]"
    return Check(
        lambda v: v is None or (is_int(v) and low <= v <= high), f"None or an int {bounds}"
    )


def flag(optional: bool = False) -> Check:
    """``True`` or ``False`` (``optional``: or ``None``)."""
    if optional:
        return Check(lambda v: v is None or isinstance(v, bool | np.bool_), "None, True or False")
    return Check(lambda v: isinstance(v, bool | np.bool_), "True or False")


def one_of(choices: Iterable[str]) -> Check:
    """One of ``choices``."""
    choices = tuple(choices)
    return Check(lambda v: v in choices, " or ".join(repr(c) for c in choices))


def probability(below_one: bool = False, why: str = "") -> Check:
    """A probability in ``[0, 1]`` (``below_one``: ``[0, 1)``, ``why`` saying why not 1)."""
    if below_one:
        return Check(lambda v: is_real(v) and 0 <= v < 1, f"a probability in [0, 1){why}")
    return Check(lambda v: is_real(v) and 0 <= v <= 1, "a probability in [0, 1]")


def option(default: Any, doc: str, check: Check | None = None, scales: str | None = None):
    """A config field with its doc (unit in brackets), its check and how it scales with the
    length scale (``"length"``, ``"speed"`` or ``None``), declared beside it."""
    if scales not in (None, "length", "speed"):
        raise ValueError(f"scales must be None, 'length' or 'speed', got {scales!r}")
    metadata = {"doc": doc, "check": check, "scales": scales}
    return dataclasses.field(default=default, metadata=metadata)


def options_of(cls: type) -> tuple[dataclasses.Field, ...]:
    """The fields of ``cls`` declared with :func:`option`, in order."""
    return tuple(f for f in dataclasses.fields(cls) if "doc" in f.metadata)


def scaled_fields(cls: type, kind: str) -> tuple[str, ...]:
    """The names of the fields of ``cls`` that scale as ``kind`` (``"length"``, ``"speed"``)."""
    return tuple(f.name for f in options_of(cls) if f.metadata["scales"] == kind)


def check_options(config: Any) -> None:
    """Runs every field's own check on ``config``, in field order."""
    for f in options_of(type(config)):
        if f.metadata["check"] is not None:
            f.metadata["check"](f.name, getattr(config, f.name))


def options_doc(cls: type) -> str:
    """The ``Attributes:`` section of ``cls``'s docstring (Google style, as napoleon and
    ``help()`` read it), from its fields' declared docs: one source for both."""
    lines = ["    Attributes:"]
    for f in options_of(cls):
        wrapped = textwrap.wrap(
            f"{f.name}: {f.metadata['doc']}", 92, break_long_words=False, break_on_hyphens=False
        )
        lines += [f"        {wrapped[0]}", *(f"            {line}" for line in wrapped[1:])]
    return "\n".join(lines) + "\n"
