"""``vform scenarios``: list the registered scenarios with their content hashes, then the
frozen suites with their entries (what ``vform compare --suite NAME`` runs)."""

from __future__ import annotations

import argparse

from vform_env import scenarios, suites


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "scenarios", help="list the built-in scenarios and the frozen suites' entries"
    )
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
    # The frozen suites (vform compare --suite NAME) and what each entry is.
    for name in suites.suite_names():
        entries = suites.suite(name)
        print(f"suite {name} ({len(entries)} entries): " + ", ".join(e.label for e in entries))
    return 0
