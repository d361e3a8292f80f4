"""Entry point of the ``vform`` command.

Each subcommand lives in its own module and registers itself through ``add_parser``; this
file only wires them together, so that ``vform --help`` lists everything.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from vform_cli import compare_cmd, plan_cmd, report_cmd, run_cmd, scenarios_cmd, train_cmd
from vform_cli.errors import UsageError
from vform_env.suites import ScenarioChangedError

__all__ = ["build_parser", "main"]

_SUBCOMMANDS = (run_cmd, report_cmd, plan_cmd, scenarios_cmd, train_cmd, compare_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vform",
        description="Layered virtual-leader DMPC for V formations of omni robots: "
        "scenarios, runs, reports, RL baselines.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _SUBCOMMANDS:
        module.add_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.handler(args) or 0)
    except (
        UsageError,
        ValueError,
        FileNotFoundError,
        FileExistsError,
        ScenarioChangedError,
    ) as exc:
        print(f"vform {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
