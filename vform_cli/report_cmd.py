"""``vform report RUN_DIR [--out DIR]``: recompute metrics.json, the tables and figures from
run.npz (moving obstacles' centres and robot failures included; an older run.npz without
them loads as a run with neither).

Into RUN_DIR itself only when it is a vform run folder (its meta.json carries vform's
marker): a run.npz copied into a folder of someone's own files is reported with ``--out``,
a new run folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vform_cli.errors import UsageError
from vform_eval.run_folder import write_report


def add_parser(commands) -> None:
    parser = commands.add_parser("report", help="recompute a run folder's metrics from run.npz")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--no-figures", action="store_true", help="tables and metrics only")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write a new run folder there instead of into RUN_DIR (needed unless RUN_DIR is "
        "a vform run folder)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="with --out: replace a vform run folder there"
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.overwrite and args.out is None:
        raise UsageError("--overwrite goes with --out (RUN_DIR's own files are rewritten anyway)")
    metrics = write_report(
        args.run_dir, figures=not args.no_figures, out=args.out, overwrite=args.overwrite
    )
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
    if args.out is not None:
        summary["out"] = str(args.out)
    print(json.dumps(summary))
    return 0
