"""``vform plan``: plot a scenario's map, raw A* path, CHOMP path and extra obstacles.

vform plan --scenario maze --out maze.png
vform plan --map examples/maps/depot.yaml --start -4.8,0 --goal 4.8,0 --scale 0.3 \
    --goal-heading 90 --out depot.png

A user map is planned as ``vform run`` plans it (:mod:`vform_cli.scenario_args`): a map
that cannot be read, a start or goal in an obstacle, or no path at the clearance is one
line on stderr and exit status 2.

The figure is one PNG file, checked before planning (a ``.png`` name, not a folder, not a
symbolic link, an existing file only with ``--overwrite``, a folder that can be written)
and written whole or not at all: drawn into a hidden temporary file beside it and renamed
over ``--out`` when complete (:func:`vform_io.paths.write_file_atomically`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vform_cli.errors import UsageError
from vform_cli.scenario_args import (
    add_scenario_args,
    apply_scale,
    build_scenario,
    check_scenario_args,
    map_task,
)
from vform_eval.plots import plot_plan
from vform_io.paths import (
    check_name_lengths,
    check_output_file,
    check_path_text,
    check_writable_folder,
    write_file_atomically,
)


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "plan", help="plot a scenario's (or your map's) planned leader path"
    )
    add_scenario_args(parser)
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument("--out", type=Path, required=True, help="output PNG file (FILE.png)")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing file --out (never a symbolic link or a folder)",
    )
    parser.set_defaults(handler=run)


def check_out(out: Path, overwrite: bool) -> Path:
    """Refuses, before any work, an ``--out`` that is not a ``.png`` file vform may write."""
    shown = str(out)
    check_path_text(out, shown)
    if out.suffix.lower() != ".png":
        raise UsageError(f"--out {shown}: give a file name ending in .png (vform plan writes PNG)")
    if out.is_dir() and not out.is_symlink():
        raise UsageError(f"{shown} is a folder; --out is the PNG file to write")
    check_output_file(out, overwrite)
    check_writable_folder(out.parent)
    check_name_lengths(out, shown, suffix=out.suffix)
    return out


def run(args: argparse.Namespace) -> int:
    # Before planning: bad flags or a bad --out must not cost the work.
    check_scenario_args(args)
    out = check_out(args.out, args.overwrite)
    options: dict = {}
    scale = apply_scale(args, options)
    scenario = build_scenario(args, args.seed, options, map_task(args))
    scaled = "" if scale is None else f", scale {scale:g}"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_file_atomically(
        out,
        lambda temporary: plot_plan(
            temporary,
            scenario.grid,
            scenario.raw_path,
            scenario.path,
            scenario.extra_obstacles,
            title=f"{scenario.name} (seed {args.seed}{scaled}): A* + CHOMP",
        ),
        overwrite=args.overwrite,
    )
    print(f"wrote {out}")
    return 0
