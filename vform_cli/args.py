"""Argument types shared by the ``vform`` subcommands."""

from __future__ import annotations

import argparse
import ast
import sys

from controllers.config import SOLVERS
from vform_cli.errors import UsageError
from vform_eval.policies import dmpc_config

__all__ = [
    "DEFAULT_SOLVER",
    "DEPRECATED_UNTIL",
    "add_deprecated",
    "add_dmpc",
    "add_env_overrides",
    "add_solver",
    "add_trust_pickle",
    "cap",
    "check_solver",
    "count",
    "dmpc_options",
    "key_value",
    "policy_options",
    "seed_list",
    "unique_pairs",
]

DEFAULT_SOLVER = "sqp"
DEPRECATED_UNTIL = "0.2"
"""The version that drops the old spellings of flags (``--policies``, ``--seeds``, ``--steps``)."""


class _Deprecated(argparse.Action):
    """An old spelling of a flag, kept for one version: stores its value as the new one
    does and says, in one line on stderr, which to use."""

    def __init__(self, option_strings, dest, new: str, **kwargs) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(
            f"{parser.prog}: warning: {option_string} is deprecated, use {self.new} "
            f"(the old spelling goes in vform {DEPRECATED_UNTIL})",
            file=sys.stderr,
        )
        setattr(namespace, self.dest, values)


def add_deprecated(parser: argparse.ArgumentParser, old: str, new: str, dest: str, type=None):
    """``old`` as a hidden alias of ``new`` (same ``dest`` and ``type``) that warns once used."""
    parser.add_argument(
        old, dest=dest, type=type, action=_Deprecated, new=new, default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )  # fmt: skip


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


def unique_pairs(flag: str, pairs: list[tuple[str, object]]) -> dict[str, object]:
    """The ``KEY=VALUE`` pairs of a repeatable ``flag`` as a dict; a key given twice is a
    one-line :class:`UsageError` (which of the two was meant cannot be guessed)."""
    keys = [key for key, _ in pairs]
    twice = sorted({key for key in keys if keys.count(key) > 1})
    if twice:
        raise UsageError(f"{flag} {', '.join(twice)} given more than once")
    return dict(pairs)


def add_trust_pickle(parser: argparse.ArgumentParser) -> None:
    """``--trust-pickle`` into ``args.trust_pickle``: let a saved model's pickles be
    unpickled (they run code when loaded; ``docs/security.md``)."""
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="load the pickles of a saved model that vform cannot read as data (an SB3 model "
        "with a pickled entry vform does not rebuild, an RLlib checkpoint without train.json, "
        "legacy statistics): a pickle runs code when loaded, so only for files you made or "
        "trust",
    )


def policy_options(args: argparse.Namespace) -> dict[str, bool]:
    """What the policy loaders take from the command line besides the specs."""
    return {"trust_pickle": bool(args.trust_pickle)}


def add_solver(parser: argparse.ArgumentParser) -> None:
    """``--solver``: the DMPC backend (``None`` when not given, so that ``--dmpc solver=``
    can name it instead; :func:`dmpc_options` resolves the two)."""
    parser.add_argument(
        "--solver",
        default=None,
        help=f"DMPC backend: {', '.join(SOLVERS)} (default {DEFAULT_SOLVER})",
    )


def add_dmpc(parser: argparse.ArgumentParser) -> None:
    """``--dmpc KEY=VALUE`` (repeatable) into ``args.dmpc``: DMPCConfig fields."""
    parser.add_argument(
        "--dmpc",
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="DMPC option (controllers.DMPCConfig field), repeatable, e.g. --dmpc "
        "separation_weight=0 for the paper's exact cost; checked before the episode",
    )


def dmpc_options(args: argparse.Namespace, uses_dmpc: bool) -> tuple[str, dict[str, object]]:
    """``(solver, fields)``: the DMPC backend (``--solver``, else ``--dmpc solver=``, else
    :data:`DEFAULT_SOLVER`) and the other ``--dmpc`` fields with their values as the config
    holds them, all checked as one :class:`controllers.DMPCConfig`
    (:func:`vform_eval.policies.dmpc_config`) before any episode. ``uses_dmpc``: whether
    the command runs the ``dmpc`` policy at all.

    Raises:
        UsageError: An unknown backend, a ``--dmpc`` key given twice, an unknown key or a
            bad value (naming it), a ``--dmpc solver=`` that differs from ``--solver``, or
            ``--dmpc`` for a command that runs no DMPC.
    """
    fields = unique_pairs("--dmpc", args.dmpc)
    if fields and not uses_dmpc:
        raise UsageError(
            f"--dmpc {', '.join(fields)}: --dmpc sets options of the dmpc policy, "
            "which this command does not run"
        )
    solver = args.solver
    if solver is None:
        solver = fields.get("solver", DEFAULT_SOLVER)
    check_solver(solver)
    try:
        resolved = dmpc_config(solver, fields).to_dict()
    except ValueError as exc:
        raise UsageError(f"--dmpc: {exc}") from None
    # As the config holds them (three weights as a tuple of floats), ready to record.
    return solver, {key: resolved[key] for key in fields if key != "solver"}


def check_solver(name: object) -> None:
    """Raises a one-line :class:`UsageError` for an unknown DMPC backend."""
    if name not in SOLVERS:
        raise UsageError(f"unknown solver {name!r}; choose from {', '.join(SOLVERS)}")


MAX_SEEDS = 100_000
"""The most seeds one command takes (each is at least one whole episode), counted before
any list is made."""
_MAX_SEED = 2**63 - 1  # vform_env.actions.MAX_SEED: what reset() takes


def seed_list(text: str) -> list[int]:
    """``0-2`` -> ``[0, 1, 2]``; ``0,3,5``; ``0-2,7``; each seed in ``[0, 2**63 - 1]``, at
    most :data:`MAX_SEEDS` of them."""
    seeds = []
    count = 0
    for item in text.split(","):
        first, dash, last = item.strip().partition("-")
        try:
            low = int(first)
            high = int(last) if dash else low
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected seeds as 0-2 or 0,3,5 (ints >= 0), got {text!r}"
            ) from None
        if high < low:
            raise argparse.ArgumentTypeError(f"seed range {item.strip()!r} runs backwards")
        if low < 0 or high > _MAX_SEED:
            raise argparse.ArgumentTypeError(
                f"seed range {item.strip()[:40]!r}: seeds are ints in [0, 2**63 - 1]"
            )
        count += high - low + 1
        if count > MAX_SEEDS:
            raise argparse.ArgumentTypeError(
                f"{text[:40]!r} lists more than {MAX_SEEDS:,} seeds (each is an episode)"
            )
        seeds.extend(range(low, high + 1))
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"a seed is listed twice in {text!r}")
    return seeds
