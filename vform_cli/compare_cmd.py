"""``vform compare``: every policy on the same frozen suite (or the same map), scored by the
same code.

vform compare --suite smoke --policy dmpc,pf,random --out /tmp/cmp
vform compare --suite smoke --policy dmpc,pf --dmpc separation_weight=0 --out /tmp/cmp_literal
vform compare --suite standard --policy dmpc,ppo:/tmp/ppo/model.zip,pf,random \
    --episodes 3 --max-steps 600 --out /tmp/cmp_standard
vform compare --suite standard --policy dmpc,rllib:/tmp/ppo_rllib --backend ray \
    --episodes 5 --out /tmp/cmp_ray
vform compare --map examples/maps/depot.yaml --start -4.8,0 --goal 4.8,0 --scale 0.3 \
    --policy dmpc,pf --seed 0-4 --out /tmp/cmp_depot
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
    policy_options,
    seed_list,
    unique_pairs,
)
from vform_cli.errors import UsageError
from vform_cli.scenario_args import (
    add_scenario_args,
    apply_scale,
    build_scenario,
    check_scenario_args,
    map_task,
)
from vform_env import suites
from vform_eval.compare import BACKENDS, compare
from vform_eval.map_task import MapEntry
from vform_eval.policies import POLICY_NAMES, PolicySpec


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "compare",
        help="compare policies on a frozen suite or a map (tables, CIs, plots)",
        description="Run every policy on the same (scenario, seed) entries of a suite (or on "
        "your --map, an entry per --seed) and "
        "write comparison.json, comparison.md and plots to --out.",
    )
    parser.add_argument(
        "--suite", default=None, help="default standard; one of " + ", ".join(suites.suite_names())
    )
    add_scenario_args(parser, scenario=False)
    parser.add_argument(
        "--seed",
        dest="seeds",
        type=seed_list,
        default=None,
        help="with --map: 0-2 or 0,3,5 (default 0), an entry per seed (a suite fixes its own)",
    )
    add_deprecated(parser, "--seeds", "--seed", "seeds", seed_list)
    parser.add_argument(
        "--policy",
        dest="policies",
        default="dmpc,pf,random",
        help="one or comma-separated: " + ", ".join(POLICY_NAMES) + " (default dmpc,pf,random)",
    )
    add_deprecated(parser, "--policies", "--policy", "policies")
    parser.add_argument("--episodes", type=count, default=1, help="episodes per entry")
    parser.add_argument("--out", type=Path, required=True, help="comparison folder to create")
    parser.add_argument("--max-steps", type=count, default=None, help="cap on episode length")
    add_solver(parser)
    add_dmpc(parser)
    add_env_overrides(
        parser,
        "env option for every episode (e.g. the ones a model was trained with)",
    )
    parser.add_argument(
        "--allow-mismatch",
        action="store_true",
        help="let a saved model drive entries built with other env options than its "
        "train.json records (refused by default, with the list of differences)",
    )
    add_trust_pickle(parser)
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="inproc",
        help="run the episodes one by one here (inproc, default) or as Ray tasks (ray, the "
        "rllib extra); the rows are the same",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="with --backend ray: join a running Ray cluster ('auto' or HOST:PORT); "
        "default: start Ray here",
    )
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a comparison folder that vform compare wrote (nothing else)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    check_scenario_args(args, source="--suite")
    if args.seeds is not None and args.map is None:
        raise UsageError("--seed goes with --map (a suite's entries fix their seeds)")
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not policies:
        raise UsageError("--policy is empty")
    if args.address is not None and args.backend != "ray":
        raise UsageError("--address names a Ray cluster: it needs --backend ray")
    uses_dmpc = any(PolicySpec.parse(p).uses_dmpc for p in policies)  # a shield runs it too
    solver, dmpc = dmpc_options(args, uses_dmpc=uses_dmpc)
    result = _compare(args, policies, solver, dmpc)
    summary = {
        p: {
            key: result["aggregates"][p][key]["mean"]
            for key in ("mean_pos_error", "collisions", "goal_reached")
        }
        for p in policies
    }
    print(json.dumps({"out": str(args.out), "policies": summary}))
    return 0


def _compare(args: argparse.Namespace, policies: list[str], solver: str, dmpc: dict) -> dict:
    overrides = unique_pairs("--set", args.overrides)
    apply_scale(args, overrides)  # compare() gives the DMPC the same length_scale
    task = map_task(args)
    if task is None:
        suite, name = args.suite or "standard", None
    else:
        # One entry per seed: the map planned for the V the options fly, at their scale.
        suite = [
            MapEntry(task, seed, build_scenario(args, seed, overrides, task))
            for seed in args.seeds or [0]
        ]
        name = task.name
    return compare(
        suite,
        policies,
        episodes=args.episodes,
        out=args.out,
        max_steps=args.max_steps,
        overrides=overrides,
        solver=solver,
        dmpc=dmpc,
        command=shlex.join(["vform", *sys.argv[1:]]),
        plots=not args.no_plots,
        progress=not args.quiet,
        overwrite=args.overwrite,
        allow_mismatch=args.allow_mismatch,
        backend=args.backend,
        address=args.address,
        name=name,
        **policy_options(args),
    )
