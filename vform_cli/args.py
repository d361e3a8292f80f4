"""Argument types shared by the ``vform`` subcommands."""

from __future__ import annotations

import argparse
import ast

__all__ = ["cap", "count", "key_value"]


def count(text: str) -> int:
    """A positive count; accepts ``200000``, ``200_000`` and ``2e5``."""
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value.is_integer() or value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return int(value)


def cap(text: str) -> int | None:
    """An episode cap in control steps, or ``none`` for whole scenarios."""
    return None if text.lower() == "none" else count(text)


def key_value(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE a Python/JSON literal (``0.5``, ``true``, ``[64, 64]``)."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    literal = {"true": "True", "false": "False", "null": "None", "none": "None"}
    try:
        value = ast.literal_eval(literal.get(raw.lower(), raw))
    except (ValueError, SyntaxError):
        value = raw
    return key.strip(), value
