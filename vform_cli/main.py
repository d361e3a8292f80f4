"""Entry point of the ``vform`` command.

Each subcommand lives in its own module and registers itself through ``add_parser``; this
file only wires them together, so that ``vform --help`` lists everything.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Sequence

from vform_cli import (
    compare_cmd,
    plan_cmd,
    report_cmd,
    run_cmd,
    scenarios_cmd,
    sweep_cmd,
    train_cmd,
)
from vform_cli.errors import UsageError, one_line
from vform_env.suites import ScenarioChangedError

__all__ = ["build_parser", "main"]

_SUBCOMMANDS = (run_cmd, report_cmd, plan_cmd, scenarios_cmd, train_cmd, compare_cmd, sweep_cmd)


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error style: one line naming the command and the fault,
    exit status 2 (argparse prints its usage block first; ``--help`` still shows it)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="vform",
        description="Layered virtual-leader DMPC for V formations of omni robots: "
        "scenarios, runs, reports, RL baselines.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _SUBCOMMANDS:
        module.add_parser(commands)
    return parser


# What a user can cause: bad arguments or files (ValueError covers MapFormatError,
# RunFormatError and OutputFolderError), any failure of the filesystem (OSError: missing
# file, permission denied, read-only or full disk, a file where a folder should be), and a
# suite scenario that changed. Anything else is a bug and keeps its traceback.
# MemoryError: a size the checks let through but this machine cannot hold (a replay buffer of
# 10^13 transitions): the user's to change, so one line too.
_USER_ERRORS = (UsageError, ValueError, OSError, MemoryError, ScenarioChangedError)
INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``vform ARGS``; returns the exit status (2: bad input, one line on stderr;
    130: interrupted)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        with warnings.catch_warnings():  # restores the default display on the way out
            # A model of unknown provenance, or one allowed to mismatch: one line, like errors.
            warnings.showwarning = lambda message, *_, **__: print(
                f"vform {args.command}: warning: {one_line(message)}", file=sys.stderr
            )
            return int(args.handler(args) or 0)
    except BrokenPipeError:
        # `vform scenarios | head -1`: the reader left, which is not an error of ours. Point
        # stdout at /dev/null so that the interpreter's final flush does not complain again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        # The run folder is written under a hidden name and removed on the way out, so an
        # interrupted command leaves nothing that looks finished.
        print(f"\nvform {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED
    except _USER_ERRORS as exc:
        print(f"vform {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
