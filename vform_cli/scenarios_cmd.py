"""``vform scenarios``: list the registered scenarios with their content hashes."""

from __future__ import annotations

import argparse

from vform_env import scenarios


def add_parser(commands) -> None:
    parser = commands.add_parser("scenarios", help="list the built-in scenarios")
    parser.add_argument("--seed", type=int, default=0, help="seed to build each scenario with")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    for name in scenarios.names():
        scenario = scenarios.get_scenario(name, args.seed)
        rows, cols = scenario.grid.shape
        print(
            f"{name:12s} {rows}x{cols} cells, {scenario.formation.num_robots} robots, "
            f"path {len(scenario.path)} points, hash {scenario.content_hash()[:12]}"
        )
    return 0
