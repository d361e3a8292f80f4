"""``vform sweep``: policies on a scenario (or a map) over a grid of env options, resumably.

vform sweep --policy dmpc --scenario paper --grid sigma_pos=0,0.1,0.2,0.4 \
    --grid measurement_dropout=0,0.1,0.3 --seed 0-2 --out runs/sweep_noise
vform sweep --policy dmpc,pf --scenario open --max-steps 300 --grid noise=true,false \
    --seed 0,3,5 --out runs/sweep_open
vform sweep --policy dmpc --scenario forest --grid sensor_bias_pos=0,0.05,0.1 \
    --seed 0-9 --backend ray --out runs/sweep_bias
vform sweep --policy dmpc --map examples/maps/depot.yaml --start -4.8,0 --goal 4.8,0 --scale 0.3 \
    --grid sigma_pos=0,0.03 --seed 0-2 --out runs/sweep_depot
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from vform_cli.args import (
    add_deprecated,
    add_dmpc,
    add_env_overrides,
    add_solver,
    add_trust_pickle,
    count,
    dmpc_options,
    key_value,
    policy_options,
    seed_list,
    unique_pairs,
)
from vform_cli.errors import UsageError
from vform_cli.scenario_args import add_scenario_args, apply_scale, check_scenario_args, map_task
from vform_eval.policies import POLICY_NAMES, PolicySpec
from vform_eval.stats import aggregate
from vform_eval.sweep import BACKENDS, sweep

__all__ = ["add_parser", "grid_axis", "run", "seed_list", "split_values"]

_CLOSING = {"[": "]", "(": ")", "{": "}"}


def split_values(text: str) -> list[str]:
    """``0,0.1,[1,2]`` -> ``["0", "0.1", "[1,2]"]``: commas split, except inside brackets
    or quotes (so a list or a string with a comma stays one value)."""
    items, depth, quote, start = [], [], None, 0
    for i, char in enumerate(text):
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in _CLOSING:
            depth.append(_CLOSING[char])
        elif depth and char == depth[-1]:
            depth.pop()
        elif char == "," and not depth:
            items.append(text[start:i])
            start = i + 1
    items.append(text[start:])
    return [item.strip() for item in items]


def grid_axis(text: str) -> tuple[str, list]:
    """``KEY=V1,V2,...`` -> ``(KEY, [V1, V2, ...])``, each value parsed as a ``--set``
    value (:func:`vform_cli.args.key_value`: ``0.5``, ``true``, ``null``, ``[64, 64]``)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=V1,V2,..., got {text!r}")
    items = split_values(raw)
    if items == [""]:
        raise argparse.ArgumentTypeError(f"{key}: no values (expected {key}=V1,V2,...)")
    if "" in items:
        raise argparse.ArgumentTypeError(f"{key}: an empty value in {raw!r}")
    return key, [key_value(f"{key}={item}")[1] for item in items]


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "sweep",
        help="run policies over a grid of env options (resumable; tables, heat maps)",
        description="Run every policy on every cell of the grid (the cartesian product of "
        "the --grid values) with every seed; write sweep.json, sweep.md and plots to --out. "
        "Each finished episode is saved at once: a rerun of the same command runs only what "
        "is missing.",
    )
    add_deprecated(parser, "--policies", "--policy", "policies")
    parser.add_argument(
        "--policy",
        dest="policies",
        default="dmpc",
        help="one or comma-separated: " + ", ".join(POLICY_NAMES) + " (default dmpc)",
    )
    add_scenario_args(parser)
    parser.add_argument(
        "--grid",
        type=grid_axis,
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="an env option (vform_env.EnvConfig field) and its values, repeatable; the "
        "cells are the cartesian product",
    )
    parser.add_argument(
        "--seed",
        dest="seeds",
        type=seed_list,
        default=[0],
        help="0-2 or 0,3,5 (default 0): scenario and reset seeds",
    )
    add_deprecated(parser, "--seeds", "--seed", "seeds", seed_list)
    parser.add_argument("--out", type=Path, required=True, help="sweep folder (resumable)")
    parser.add_argument("--max-steps", type=count, default=None, help="cap on episode length")
    parser.add_argument("--robots", type=int, default=None, help="number of robots N")
    add_solver(parser)
    add_dmpc(parser)
    add_env_overrides(parser, "a fixed env option for every episode (not gridded)")
    parser.add_argument(
        "--allow-mismatch",
        action="store_true",
        help="let a saved model drive envs built with other options than its train.json "
        "records (refused by default)",
    )
    add_trust_pickle(parser)
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="inproc",
        help="episodes one by one here (inproc, default) or as Ray tasks (ray, the rllib extra)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="with --backend ray: join a running Ray cluster ('auto' or HOST:PORT)",
    )
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="clear what vform sweep wrote in --out and run everything again (nothing else "
        "is ever removed)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def _fixed(args: argparse.Namespace) -> dict:
    fixed = unique_pairs("--set", args.overrides)
    if args.robots is not None:
        if "num_robots" in fixed:
            raise UsageError("num_robots is given twice (--robots and --set)")
        fixed["num_robots"] = args.robots
    if "max_steps" in fixed and args.max_steps is not None:
        raise UsageError("max_steps is given twice (--max-steps and --set)")
    apply_scale(args, fixed)  # sweep() gives the DMPC the same length_scale
    return fixed


def run(args: argparse.Namespace) -> int:
    check_scenario_args(args)
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not policies:
        raise UsageError("--policy is empty")
    if not args.grid:
        raise UsageError("give at least one --grid KEY=V1,V2,...")
    if args.address is not None and args.backend != "ray":
        raise UsageError("--address names a Ray cluster: it needs --backend ray")
    grid = {}
    for key, values in args.grid:
        if key in grid:
            raise UsageError(f"--grid {key} given more than once")
        grid[key] = values
    fixed = _fixed(args)
    uses_dmpc = any(PolicySpec.parse(p).uses_dmpc for p in policies)  # a shield runs it too
    solver, dmpc = dmpc_options(args, uses_dmpc=uses_dmpc)
    outcome = sweep(
        args.out,
        grid,
        policies=policies,
        scenario=args.scenario or "paper",
        seeds=args.seeds,
        overrides=fixed,
        max_steps=args.max_steps,
        solver=solver,
        dmpc=dmpc,
        command=shlex.join(["vform", *sys.argv[1:]]),
        plots=not args.no_plots,
        progress=not args.quiet,
        overwrite=args.overwrite,
        allow_mismatch=args.allow_mismatch,
        backend=args.backend,
        address=args.address,
        log=lambda text: print(f"vform sweep: {text}", file=sys.stderr),
        map_task=map_task(args),
        **policy_options(args),
    )
    result = outcome.result
    summary = {}
    for policy in result["policies"]:
        overall = aggregate([r for r in result["rows"] if r["policy"] == policy])
        summary[policy] = {
            key: overall[key]["mean"] for key in ("goal_reached", "collisions", "mean_pos_error")
        }
    print(
        json.dumps(
            {
                "out": str(args.out),
                "episodes": result["episodes"],
                "reused": outcome.reused,
                "ran": outcome.ran,
                "policies": summary,
            }
        )
    )
    return 0
