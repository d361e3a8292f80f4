"""Agent transitions per second through the SB3 adapter: in-process vs worker processes.

Two measurements per variant and sub-env count: raw ``VecEnv.step`` with fixed actions (the
adapter's own cost on top of the env), and PPO training (``learn``) with the defaults of
:func:`baselines.train.default_hyperparameters`. The last line is a JSON object.

    python benchmarks/rl_throughput.py [--envs 1 2 4] [--steps 2000] [--train-steps 20480]
                                       [--torch-threads N] [--quick]
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
import torch
from stable_baselines3 import PPO

import vform_env
from baselines.sb3 import make_vec_env
from baselines.train import default_hyperparameters

from _common import emit, parse_args, require_at_least

# One PPO rollout (n_steps = 256) and its update: the least that exercises learn().
QUICK = {"envs": [1], "steps": 100, "train_steps": 256}


def _venv(n: int, processes: bool):
    fn = functools.partial(vform_env.parallel_env, "cluttered", max_steps=500)
    return make_vec_env([fn] * n, processes=processes)


def step_rate(n: int, processes: bool, steps: int) -> float:
    venv = _venv(n, processes)
    try:
        venv.seed(0)
        venv.reset()
        actions = np.full((venv.num_envs, 3), 0.3, dtype=np.float32)
        venv.step(actions)  # the first step pays for lazy set-up
        start = time.perf_counter()
        for _ in range(steps):
            venv.step(actions)
        return steps * venv.num_envs / (time.perf_counter() - start)
    finally:
        venv.close()


def train_rate(n: int, processes: bool, timesteps: int) -> float:
    venv = _venv(n, processes)
    try:
        model = PPO("MlpPolicy", venv, seed=0, device="cpu", **default_hyperparameters("ppo"))
        start = time.perf_counter()
        model.learn(timesteps)
        return model.num_timesteps / (time.perf_counter() - start)
    finally:
        venv.close()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=2000, help="VecEnv steps per variant")
    parser.add_argument("--train-steps", type=int, default=20480, help="PPO transitions")
    # Under load torch's default intra-op thread count can cost an order of magnitude in
    # PPO throughput, so the count used is always reported; 0 leaves torch's default.
    parser.add_argument("--torch-threads", type=int, default=0, help="torch intra-op threads")
    args = parse_args(parser, QUICK, argv)
    require_at_least(
        parser, args, {"--envs": 1, "--steps": 1, "--train-steps": 1, "--torch-threads": 0}
    )
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    results = []
    for n in args.envs:
        for processes in (False, True):
            row = {
                "sub_envs": n,
                "variant": "subproc" if processes else "inproc",
                "step_transitions_per_s": round(step_rate(n, processes, args.steps)),
                "ppo_transitions_per_s": round(train_rate(n, processes, args.train_steps)),
            }
            print(
                f"{n} sub-env(s), {row['variant']:<7}: "
                f"{row['step_transitions_per_s']:>7} transitions/s stepping, "
                f"{row['ppo_transitions_per_s']:>6} transitions/s training PPO"
            )
            results.append(row)
    return emit(
        {
            "rows": results,
            "steps": args.steps,
            "train_steps": args.train_steps,
            "torch_threads": torch.get_num_threads(),
            "quick": args.quick,
        }
    )


if __name__ == "__main__":
    main()
