"""``vform train``: train PPO or SAC, one policy shared by every robot.

vform train --algo ppo --scenario open --timesteps 200000 --seed 0 --out /tmp/ppo_open
vform train --algo sac --suite smoke --timesteps 50000 --out /tmp/sac --envs 1
vform train --algo ppo --scenario open --timesteps 400000 --out /tmp/ppo_open \
    --resume /tmp/ppo_open/checkpoints/ppo_200000_steps.zip
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from vform_cli.args import add_env_overrides, cap, count, key_value, unique_pairs
from vform_cli.errors import UsageError
from vform_eval.policies import TRAINED_KINDS

VEC_CHOICES = ("auto", "subproc", "inproc")


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "train",
        help="train a PPO/SAC baseline (one shared policy for all robots)",
        description="Train PPO or SAC with parameter sharing; writes DIR/model.zip, "
        "DIR/train.json, TensorBoard logs in DIR/tb and checkpoints in DIR/checkpoints. "
        "Timesteps count robot transitions (an env step of N robots counts N).",
    )
    parser.add_argument("--algo", required=True, choices=TRAINED_KINDS)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenario", help="train on one scenario (built with --seed)")
    source.add_argument("--suite", help="cycle training episodes over a suite's scenarios")
    parser.add_argument("--timesteps", type=count, required=True, help="total robot transitions")
    parser.add_argument("--seed", type=int, default=0, help="model, env and scenario seed")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--envs", type=count, default=2, help="sub-envs (default 2)")
    parser.add_argument(
        "--resume",
        type=Path,
        default=None,
        help="checkpoint .zip to continue; the run keeps its hyperparameters (an --hp that "
        "differs from them is an error)",
    )
    parser.add_argument(
        "--max-steps",
        type=cap,
        default=500,
        help="training episode cap in control steps, or 'none' (default 500)",
    )
    add_env_overrides(
        parser,
        "env override (EnvConfig field), repeatable, e.g. --set collision=20",
    )
    parser.add_argument(
        "--hp",
        type=key_value,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="hyperparameter override, repeatable, e.g. --hp learning_rate=1e-4; checked "
        "(key known to the algorithm, value's type and range) before training starts",
    )
    parser.add_argument(
        "--checkpoint-every", type=count, default=50_000, help="robot transitions per checkpoint"
    )
    parser.add_argument(
        "--torch-threads",
        type=count,
        default=None,
        metavar="N",
        help="torch intra-op threads of the learner (default 1: its small nets gain ~3%% "
        "from a second thread, and a thread on a core that the env workers or other jobs "
        "use stalls training 20x); recorded in train.json",
    )
    parser.add_argument(
        "--vec",
        choices=VEC_CHOICES,
        default="auto",
        help="sub-envs in worker processes (subproc), in this process (inproc), or "
        "subproc only when there are more cores than sub-envs (auto)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace DIR/model.zip")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # SB3 and torch load only when a training actually starts: `vform --help` stays fast.
    from baselines.train import train

    overrides = unique_pairs("--set", args.overrides)
    hyperparameters = unique_pairs("--hp", args.hp)
    if "max_steps" in overrides:
        raise UsageError("give the episode cap as --max-steps, not --set max_steps=...")
    if args.resume is not None and not args.resume.is_file():
        raise UsageError(f"checkpoint {args.resume} not found")
    result = train(
        args.algo,
        args.scenario if args.scenario is not None else f"suite:{args.suite}",
        args.timesteps,
        args.seed,
        args.out,
        n_envs=args.envs,
        resume=args.resume,
        max_steps=args.max_steps,
        overrides=overrides,
        hyperparameters=hyperparameters,
        checkpoint_every=args.checkpoint_every,
        processes={"auto": None, "subproc": True, "inproc": False}[args.vec],
        torch_threads=args.torch_threads,
        progress=not args.quiet,
        overwrite=args.overwrite,
        command=shlex.join(["vform", *sys.argv[1:]]),
    )
    summary = result.summary
    print(
        json.dumps(
            {
                "model": str(result.model_path),
                "num_timesteps": summary["num_timesteps"],
                "wall_time_s": summary["wall_time_s"],
            }
        )
    )
    return 0
