"""``vform plan``: plot a scenario's map, raw A* path, CHOMP path and extra obstacles."""

from __future__ import annotations

import argparse
from pathlib import Path

from vform_cli.errors import UsageError
from vform_env import scenarios
from vform_eval.plots import plot_plan
from vform_eval.safe_output import check_writable_folder


def add_parser(commands) -> None:
    parser = commands.add_parser("plan", help="plot a scenario's planned leader path")
    parser.add_argument("--scenario", required=True, help=f"one of {', '.join(scenarios.names())}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="output PNG file")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # Before planning: a bad --out must not cost the work.
    if args.out.is_dir():
        raise UsageError(f"{args.out} is a folder; --out is the PNG file to write")
    check_writable_folder(args.out.parent)
    scenario = scenarios.get_scenario(args.scenario, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_plan(
        args.out,
        scenario.grid,
        scenario.raw_path,
        scenario.path,
        scenario.extra_obstacles,
        title=f"{scenario.name} (seed {args.seed}): A* + CHOMP",
    )
    print(f"wrote {args.out}")
    return 0
