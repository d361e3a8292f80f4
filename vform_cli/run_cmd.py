"""``vform run``: one episode of a policy on a scenario, written as a run folder.

vform run --scenario paper --policy dmpc --out runs/paper
vform run --scenario paper --dmpc separation_weight=0 --out runs/paper_literal
vform run --map my_map.png --start 5,5 --goal 90,40 --policy dmpc --out runs/mine
vform run --map examples/maps/depot.yaml --start -4.8,0 --goal 4.8,0 --scale 0.3 --out runs/depot
vform run --scenario paper --moving people.yaml --set failures=robot_1@40:stop --out runs/busy
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import vform_env
from vform_cli.args import (
    add_deprecated,
    add_dmpc,
    add_env_overrides,
    add_solver,
    add_trust_pickle,
    count,
    dmpc_options,
    policy_options,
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
from vform_env.moving import load_moving
from vform_eval.map_task import scaled_dmpc
from vform_eval.policies import POLICY_NAMES, PolicySpec, make_policy
from vform_eval.rollout import record_episode
from vform_eval.run_folder import save_run
from vform_eval.safe_output import check_output_folder

# Above this many robots the printed summary gives the mean and worst error, not every one.
_LISTED_ROBOTS = 20


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "run", help="run one episode and write a run folder (tables, figures, arrays)"
    )
    add_scenario_args(parser)
    parser.add_argument("--policy", default="dmpc", help=", ".join(POLICY_NAMES))
    parser.add_argument("--out", type=Path, required=True, help="run folder to create")
    parser.add_argument("--seed", type=int, default=0, help="scenario and noise seed")
    parser.add_argument("--robots", type=int, default=None, help="number of robots N")
    add_solver(parser)
    add_dmpc(parser)
    parser.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="measurement noise (default: the scenario's, on)",
    )
    parser.add_argument(
        "--max-steps", type=count, default=None, help="cap on episode length [control steps]"
    )
    add_deprecated(parser, "--steps", "--max-steps", "max_steps", count)
    parser.add_argument(
        "--moving",
        type=Path,
        default=None,
        metavar="FILE",
        help="add the moving obstacles of a YAML/JSON file (moving_obstacles: [{radius, speed, "
        "waypoints, mode, start_delay}]) to the scenario",
    )
    add_env_overrides(
        parser,
        "any other env option (vform_env.EnvConfig field), e.g. the ones a model was trained with",
    )
    parser.add_argument("--video", action="store_true", help="also write an mp4 (ffmpeg) or gif")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing vform run folder (no other folder is ever replaced)",
    )
    parser.add_argument(
        "--allow-mismatch",
        action="store_true",
        help="evaluate a trained model under env options other than those it was trained with",
    )
    add_trust_pickle(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def env_overrides(args: argparse.Namespace) -> dict:
    """``--set`` options merged with the flags that name EnvConfig fields (``--robots``,
    ``--noise``, ``--max-steps``, ``--scale``), each given once; validated as an
    :class:`EnvConfig`."""
    overrides = unique_pairs("--set", args.overrides)
    named = {"num_robots": args.robots, "noise": args.noise, "max_steps": args.max_steps}
    for key, value in named.items():
        if value is not None:
            if key in overrides:
                raise UsageError(f"{key} is given twice (a flag and --set)")
            overrides[key] = value
    apply_scale(args, overrides)
    vform_env.EnvConfig.from_overrides(overrides)  # a typo or bad value fails here
    return overrides


def _json_value(value):
    """A ``--set`` value as ``meta.json`` holds it (a tuple as a list)."""
    return [_json_value(v) for v in value] if isinstance(value, tuple | list) else value


def build_env(args: argparse.Namespace, overrides: dict | None = None):
    """The env of ``args``: the scenario (``--scenario`` or ``--map``, built for the V the
    options fly) with ``--moving``'s obstacles added, under the env options given
    (``overrides``: :func:`env_overrides` of ``args``, worked out once by the caller); a bad
    option or file fails here, before any episode."""
    check_scenario_args(args)
    overrides = env_overrides(args) if overrides is None else overrides
    # The file first: a malformed one is reported before a scenario is planned.
    moving = load_moving(args.moving) if args.moving is not None else ()
    scenario = build_scenario(args, args.seed, overrides, map_task(args))
    if moving:
        scenario = scenario.with_moving(moving)
    return vform_env.parallel_env(scenario, **overrides)


def run(args: argparse.Namespace) -> int:
    # Before the episode: a refused or unwritable --out, a bad policy or DMPC option must
    # not cost a whole run.
    check_scenario_args(args)
    check_output_folder(args.out, args.overwrite)
    spec = PolicySpec.parse(args.policy)
    solver, dmpc = dmpc_options(args, uses_dmpc=spec.uses_dmpc)
    given = env_overrides(args)
    env = build_env(args, given)
    if spec.uses_dmpc and env.length_scale != 1:
        # The DMPC at the env's length scale (--scale's, or the scenario's own).
        dmpc = scaled_dmpc(dmpc, {"length_scale": env.length_scale})
    policy = make_policy(
        spec,
        env,
        solver=solver,
        seed=args.seed,
        allow_mismatch=args.allow_mismatch,
        dmpc=dmpc,
        **policy_options(args),
    )
    record = record_episode(
        env,
        policy,
        seed=args.seed,
        progress=not args.quiet,
        description=f"{args.policy} on {env.scenario.name}",
    )
    record.meta.update({"policy": args.policy, "solver": solver if spec.uses_dmpc else None})
    if dmpc:
        # Only the fields given, and only then: a default run's meta.json stays as it was.
        record.meta["dmpc"] = dmpc
    # What the command line gave (record_episode's env_options is what the env ran under,
    # the moving_obstacles it flew among); likewise only when given.
    if given:
        record.meta["env_overrides"] = {k: _json_value(v) for k, v in given.items()}
    if args.moving is not None:
        record.meta["moving_file"] = str(args.moving)
    metrics = save_run(record, args.out, video=args.video, overwrite=args.overwrite)
    summary = {
        "out": str(args.out),
        "goal_reached": metrics["goal_reached"],
        "time_to_goal_s": metrics["time_to_goal_s"],
        "collisions": metrics["collisions"],
        "min_clearance": metrics["min_clearance"],
    }
    errors = {k: round(v["pos_error"]["avg"], 4) for k, v in metrics["robots"].items()}
    if len(errors) <= _LISTED_ROBOTS:
        summary["avg_pos_error"] = errors
    else:  # one line a terminal can show: the mean and the worst (metrics.json has them all)
        worst = max(errors, key=errors.get)
        summary["avg_pos_error_mean"] = round(sum(errors.values()) / len(errors), 4)
        summary["avg_pos_error_max"] = {worst: errors[worst]}
    if metrics["moving_obstacles"]:
        summary["min_moving_clearance"] = metrics["min_moving_clearance"]
    if metrics["failures"]:
        summary["failures"] = [
            f"{f['agent']}@{f['time_s']:g}:{f['mode']}" for f in metrics["failures"]
        ]
    if "solver" in metrics:
        summary["mean_solve_s"] = metrics["solver"]["mean_solve_s"]
    print(json.dumps(summary))
    return 0
