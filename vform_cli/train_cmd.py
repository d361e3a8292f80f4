"""``vform train``: train PPO or SAC (SB3) or PPO, APPO or SAC (RLlib), one policy shared
by every robot; or imitate the DMPC (``bc``, ``dagger``: :mod:`baselines.imitation`).

vform train --algo ppo --scenario open --timesteps 200000 --seed 0 --out /tmp/ppo_open
vform train --algo bc --suite standard --timesteps 500000 --out /tmp/bc
vform train --algo dagger --suite standard --timesteps 500000 --hp rounds=5 --out /tmp/dagger
vform train --algo ppo --suite standard --timesteps 1e6 --init /tmp/dagger --out /tmp/ppo_init
vform train --algo sac --suite smoke --timesteps 50000 --out /tmp/sac --envs 1
vform train --algo bc --map examples/maps/depot.yaml --start -4.8,0 --goal 4.8,0 --scale 0.3 \
    --timesteps 300000 --out /tmp/bc_depot
vform train --algo ppo --scenario open --timesteps 400000 --out /tmp/ppo_open \
    --resume /tmp/ppo_open/checkpoints/ppo_200000_steps.zip
vform train --backend rllib --algo appo --scenario open --timesteps 200000 --env-runners 2 \
    --out /tmp/appo_open
vform train --backend rllib --algo ppo --suite standard --timesteps 1e6 --env-runners 16 \
    --address auto --out /tmp/ppo_cluster
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import sys
from pathlib import Path

from vform_cli.args import (
    add_env_overrides,
    add_trust_pickle,
    cap,
    count,
    key_value,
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
from vform_eval.map_task import MapEntry
from vform_eval.policies import TRAINED_KINDS

VEC_CHOICES = ("auto", "subproc", "inproc")
BACKENDS = ("sb3", "rllib")
# baselines.rllib_hyperparameters.ALGORITHMS' keys; named here so that `vform --help` does
# not import Ray.
RLLIB_ALGOS = ("ppo", "appo", "sac")
# baselines.sb3.IMITATION_ALGOS (named here for the same reason): trained by imitation of
# the DMPC, saved as PPO models.
IMITATION_ALGOS = ("bc", "dagger")
# baselines.train.REWARD_SCALINGS (named here for the same reason).
REWARD_SCALINGS = ("auto", "running-std", "none")
# baselines.hyperparameters.MAPPO: PPO with a centralised critic, on TorchRL (the default
# backend's flags; no --resume, --init or --vec).
MAPPO_ALGO = "mappo"
# Flags of one backend only: given with the other, they are an error, not ignored.
_SB3_ONLY = {
    "resume": "--resume",
    "vec": "--vec",
    "init": "--init",
    "reward_scaling": "--reward-scaling",
}
# Flags of the RL algorithms that an imitation has no use for.
_RL_ONLY = {
    "resume": "--resume",
    "vec": "--vec",
    "init": "--init",
    "envs": "--envs",
    "checkpoint_every": "--checkpoint-every",
    "reward_scaling": "--reward-scaling",
}
_RL_MAX_STEPS = 500  # the RL default episode cap (imitation: whole scenarios)
# Robot transitions between checkpoints: at 20,000 a second, one every 50 s, a learning
# curve's points (studies/learning_curves.py).
DEFAULT_CHECKPOINT_EVERY = 1_000_000
_UNSET = object()
_RLLIB_ONLY = {"env_runners": "--env-runners", "address": "--address", "num_cpus": "--num-cpus"}


def add_parser(commands) -> None:
    parser = commands.add_parser(
        "train",
        help="train a PPO/SAC (SB3) or PPO/APPO/SAC (RLlib) baseline, or imitate the DMPC "
        "(bc, dagger); one shared policy",
        description="Train with parameter sharing; writes DIR/model.zip (SB3) or "
        "DIR/checkpoint (RLlib), DIR/train.json, TensorBoard logs in DIR/tb and checkpoints "
        "in DIR/checkpoints. Timesteps count robot transitions (an env step of N robots "
        "counts N). bc / dagger fit PPO's actor to the DMPC's commands (behaviour cloning; "
        "DAgger: the learner drives, the DMPC labels every state, the data aggregate); "
        "timesteps is then the budget of labelled transitions, and DIR holds model.zip "
        "(a PPO model: bc:DIR/model.zip, or --init DIR) and train.json only.",
    )
    parser.add_argument(
        "--algo",
        required=True,
        choices=sorted({*TRAINED_KINDS, *IMITATION_ALGOS, MAPPO_ALGO, *RLLIB_ALGOS}),
        help="ppo or sac (sb3); mappo (PPO with a centralised critic on state(), TorchRL); "
        "bc or dagger (sb3: imitation of the DMPC; --hp epochs, batch_size, learning_rate, "
        "policy_kwargs, and dagger's rounds, beta_decay); ppo, appo or sac (rllib)",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="sb3",
        help="stable-baselines3 in this process (default), or RLlib's new API stack on Ray "
        "(the rllib extra; --hp keys are then RLlib's names, e.g. lr, "
        "train_batch_size_per_learner, fcnet_hiddens)",
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--scenario", help="train on one scenario (built with --seed)")
    source.add_argument("--suite", help="cycle training episodes over a suite's scenarios")
    parser.add_argument("--timesteps", type=count, required=True, help="total robot transitions")
    parser.add_argument("--seed", type=int, default=0, help="model, env and scenario seed")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--envs",
        type=count,
        default=None,
        help="sub-envs (sb3, default 64: one vector env in this process) or envs per env "
        "runner (rllib, default 1)",
    )
    parser.add_argument(
        "--resume",
        type=Path,
        default=None,
        help="checkpoint .zip to continue; the run keeps its hyperparameters (an --hp that "
        "differs from them is an error)",
    )
    parser.add_argument(
        "--init",
        type=Path,
        default=None,
        metavar="PATH",
        help="sb3 ppo: start from the policy of a PPO model .zip or training folder, e.g. "
        "a bc or dagger one (its policy_kwargs are the run's; its train.json env options "
        "must match)",
    )
    parser.add_argument(
        "--max-steps",
        type=cap,
        default=_UNSET,
        help=f"training episode cap in control steps, or 'none' (default {_RL_MAX_STEPS}; "
        "bc / dagger: none, whole scenarios)",
    )
    add_env_overrides(
        parser,
        "env override (EnvConfig field), repeatable, e.g. --set collision=20",
    )
    add_scenario_args(parser, scenario=False)  # --map ... (planned with --seed), --scale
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
        "--checkpoint-every",
        type=count,
        default=None,
        help=f"robot transitions per checkpoint (default {DEFAULT_CHECKPOINT_EVERY})",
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
        default=None,
        help="sb3: sub-envs in worker processes (subproc), in this process (inproc), or "
        "subproc only when there are more cores than sub-envs (auto, the default)",
    )
    parser.add_argument(
        "--env-runners",
        type=int,
        default=None,
        metavar="K",
        help="rllib: remote EnvRunner actors sampling in parallel (default 0: the driver samples)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="rllib: join a running Ray cluster ('auto' or HOST:PORT); default: start Ray "
        "in this process",
    )
    parser.add_argument(
        "--num-cpus",
        type=count,
        default=None,
        metavar="N",
        help="rllib: CPUs of the Ray started here (default: this machine's, at least one "
        "per env runner plus the learner's)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the training in DIR (only what vform train wrote; the old one is kept "
        "until the new one is written)",
    )
    add_trust_pickle(parser)
    parser.add_argument(
        "--shield",
        action="store_true",
        help="ppo / sac / mappo: filter the learner's commands through the DMPC's safety "
        "shield while it trains (in-process envs; a few thousand transitions/s); train.json "
        "records the commands it changed and the training envs' contacts",
    )
    parser.add_argument(
        "--reward-scaling",
        choices=REWARD_SCALINGS,
        default=None,
        help="sb3: divide rewards by a running estimate of the return's std (running-std), "
        "pass them as they are (none), or scale only the paper reward's (auto, the default)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def _check_backend_flags(args: argparse.Namespace) -> None:
    """The flags of the other backend, or an algorithm this backend lacks: one line each."""
    algos = (
        RLLIB_ALGOS if args.backend == "rllib" else (*TRAINED_KINDS, *IMITATION_ALGOS, MAPPO_ALGO)
    )
    if args.algo not in algos:
        raise UsageError(
            f"--algo {args.algo} needs --backend rllib"
            if args.algo in RLLIB_ALGOS
            else f"--algo {args.algo} is not an {args.backend} algorithm"
        )
    other = _SB3_ONLY if args.backend == "rllib" else _RLLIB_ONLY
    for dest, flag in other.items():
        if getattr(args, dest) is not None:
            backend = "sb3" if args.backend == "rllib" else "rllib"
            raise UsageError(f"{flag} is a --backend {backend} option")
    if args.env_runners is not None and args.env_runners < 0:
        raise UsageError(f"--env-runners must be >= 0, got {args.env_runners}")
    if args.address is not None and args.num_cpus is not None:
        raise UsageError("--num-cpus sizes a Ray started here: it does not go with --address")
    if args.algo in IMITATION_ALGOS and args.backend == "sb3":
        for dest, flag in _RL_ONLY.items():
            if getattr(args, dest) is not None:
                raise UsageError(f"{flag} is for ppo/sac training, not for --algo {args.algo}")
    if args.init is not None and args.algo != "ppo":
        raise UsageError(f"--init starts a ppo training, not --algo {args.algo}")
    if args.shield and (args.backend == "rllib" or args.algo in IMITATION_ALGOS):
        raise UsageError(f"--shield is for ppo, sac and mappo (sb3), not --algo {args.algo}")
    if args.algo == MAPPO_ALGO:
        for dest, flag in (
            ("resume", "--resume"),
            ("vec", "--vec"),
            ("reward_scaling", "--reward-scaling"),
        ):
            if getattr(args, dest) is not None:
                raise UsageError(f"{flag} is for ppo/sac training, not for --algo mappo")
    if args.init is not None and args.resume is not None:
        raise UsageError("--init starts a new training: it does not go with --resume")


def _target(args: argparse.Namespace, overrides: dict):
    """What to train on: ``--scenario``'s or ``--suite``'s name, or for ``--map`` (the file
    read here: a bad one fails now) a function returning its entry, planned for ``--seed``,
    the V and the length scale of the env options; the training calls it after every check
    of its own (:func:`baselines.training_envs.resolve_tasks`)."""
    task = map_task(args)
    if task is None:
        return args.scenario if args.scenario is not None else f"suite:{args.suite}"
    return functools.partial(_map_entries, args, overrides, task)


def _map_entries(args: argparse.Namespace, overrides: dict, task) -> tuple[MapEntry]:
    return (MapEntry(task, args.seed, build_scenario(args, args.seed, overrides, task)),)


def run(args: argparse.Namespace) -> int:
    check_scenario_args(args, "--suite" if args.suite is not None else "--scenario")
    if args.map is None and args.scenario is None and args.suite is None:
        raise UsageError("give --scenario NAME, --suite NAME or --map FILE")
    _check_backend_flags(args)
    if args.max_steps is _UNSET:
        args.max_steps = None if args.algo in IMITATION_ALGOS else _RL_MAX_STEPS
    if args.checkpoint_every is None and args.algo not in IMITATION_ALGOS:
        args.checkpoint_every = DEFAULT_CHECKPOINT_EVERY
    overrides = unique_pairs("--set", args.overrides)
    # The env option length_scale: recorded in train.json, so a model trained at one scale
    # is refused on envs of another (--allow-mismatch aside).
    apply_scale(args, overrides)
    hyperparameters = unique_pairs("--hp", args.hp)
    if "max_steps" in overrides:
        raise UsageError("give the episode cap as --max-steps, not --set max_steps=...")
    target = _target(args, overrides)
    if args.backend == "rllib":
        return _run_rllib(args, target, overrides, hyperparameters)
    # SB3 and torch load only when a training actually starts: `vform --help` stays fast.
    from baselines.train import train

    if args.resume is not None and not args.resume.is_file():
        raise UsageError(f"checkpoint {args.resume} not found")
    if args.init is not None and not (args.init.is_file() or (args.init / "model.zip").is_file()):
        raise UsageError(f"init model {args.init} not found (a .zip, or a folder with model.zip)")
    if args.algo in IMITATION_ALGOS:
        return _run_imitation(args, target, overrides, hyperparameters, train)
    result = train(
        args.algo,
        target,
        args.timesteps,
        args.seed,
        args.out,
        **({} if args.envs is None else {"n_envs": args.envs}),
        resume=args.resume,
        max_steps=args.max_steps,
        overrides=overrides,
        hyperparameters=hyperparameters,
        checkpoint_every=args.checkpoint_every,
        processes={"auto": None, "subproc": True, "inproc": False}[args.vec or "auto"],
        torch_threads=args.torch_threads,
        progress=not args.quiet,
        overwrite=args.overwrite,
        command=shlex.join(["vform", *sys.argv[1:]]),
        init=args.init,
        shield=args.shield,
        trust_pickle=args.trust_pickle,
        reward_scaling=args.reward_scaling or "auto",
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


def _run_imitation(
    args: argparse.Namespace, target, overrides: dict, hyperparameters: dict, train
) -> int:
    """bc / dagger; prints the model, the labelled transitions and each round's losses."""
    result = train(
        args.algo,
        target,
        args.timesteps,
        args.seed,
        args.out,
        max_steps=args.max_steps,
        overrides=overrides,
        hyperparameters=hyperparameters,
        torch_threads=args.torch_threads,
        progress=not args.quiet,
        overwrite=args.overwrite,
        command=shlex.join(["vform", *sys.argv[1:]]),
    )
    summary = result.summary
    rounds = [
        {key: record[key] for key in ("round", "beta", "dataset", "loss_before", "loss")}
        for record in summary["imitation"]["rounds"]
    ]
    print(
        json.dumps(
            {
                "model": str(result.model_path),
                "num_timesteps": summary["num_timesteps"],
                "wall_time_s": summary["wall_time_s"],
                "rounds": rounds,
            }
        )
    )
    return 0


def _run_rllib(args: argparse.Namespace, target, overrides: dict, hyperparameters: dict) -> int:
    # Ray and RLlib load only for an RLlib training (the rllib extra); every argument is
    # checked by train_rllib before Ray starts.
    try:
        from baselines.rllib import train_rllib
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] != "ray":
            raise
        raise UsageError("--backend rllib needs Ray: pip install 'vform[rllib]'") from None

    result = train_rllib(
        args.algo,
        target,
        args.timesteps,
        args.seed,
        args.out,
        n_envs=1 if args.envs is None else args.envs,
        env_runners=0 if args.env_runners is None else args.env_runners,
        address=args.address,
        num_cpus=args.num_cpus,
        max_steps=args.max_steps,
        overrides=overrides,
        hyperparameters=hyperparameters,
        checkpoint_every=args.checkpoint_every,
        torch_threads=args.torch_threads,
        progress=not args.quiet,
        overwrite=args.overwrite,
        command=shlex.join(["vform", *sys.argv[1:]]),
    )
    summary = result.summary
    print(
        json.dumps(
            {
                "checkpoint": str(result.checkpoint),
                "num_timesteps": summary["num_timesteps"],
                "wall_time_s": summary["wall_time_s"],
            }
        )
    )
    return 0
