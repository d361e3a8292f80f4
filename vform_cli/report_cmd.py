"""``vform report RUN_DIR``: recompute metrics.json, the tables and figures from run.npz."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vform_eval.run_folder import write_report


def add_parser(commands) -> None:
    parser = commands.add_parser("report", help="recompute a run folder's metrics from run.npz")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--no-figures", action="store_true", help="tables and metrics only")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    metrics = write_report(args.run_dir, figures=not args.no_figures)
    print(
        json.dumps(
            {
                "run_dir": str(args.run_dir),
                "goal_reached": metrics["goal_reached"],
                "collisions": metrics["collisions"],
            }
        )
    )
    return 0
