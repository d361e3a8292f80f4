"""``vform report RUN_DIR``: recompute metrics.json, the tables and figures from run.npz
(moving obstacles' centres and robot failures included; an older run.npz without them loads
as a run with neither)."""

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
    summary = {
        "run_dir": str(args.run_dir),
        "goal_reached": metrics["goal_reached"],
        "collisions": metrics["collisions"],
        "min_clearance": metrics["min_clearance"],
    }
    if metrics["moving_obstacles"]:
        summary["min_moving_clearance"] = metrics["min_moving_clearance"]
    if metrics["failures"]:
        summary["failures"] = [f["agent"] for f in metrics["failures"]]
    print(json.dumps(summary))
    return 0
