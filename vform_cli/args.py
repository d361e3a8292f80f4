"""Argument types shared by the ``vform`` subcommands."""

from __future__ import annotations

import argparse
import ast

from controllers.config import SOLVERS
from vform_cli.errors import UsageError

__all__ = ["add_env_overrides", "add_solver", "cap", "check_solver", "count", "key_value"]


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


def add_env_overrides(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``: EnvConfig options."""
    parser.add_argument(
        "--set",
        dest="overrides",
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=help_text,
    )


def add_solver(parser: argparse.ArgumentParser) -> None:
    """``--solver``: the DMPC backend."""
    parser.add_argument("--solver", default="sqp", help="DMPC backend: " + ", ".join(SOLVERS))


def check_solver(name: str) -> None:
    """Raises a one-line :class:`UsageError` for an unknown DMPC backend."""
    if name not in SOLVERS:
        raise UsageError(f"unknown solver {name!r}; choose from {', '.join(SOLVERS)}")
