"""Robot transitions per second through the SB3 adapters: the vector env, per-env dicts,
worker processes.

Three variants: ``vector`` (:class:`baselines.sb3_vector.VectorAgentVecEnv` over one
:class:`vform_env.VectorVFormationEnv`: what ``vform train`` steps in-process), ``inproc``
(:class:`baselines.sb3.AgentVecEnv`, one parallel env and its dicts per sub-env) and
``subproc`` (a worker process per sub-env). Two measurements per variant and sub-env count:
raw ``VecEnv.step`` with fixed actions (the adapter's own cost on top of the env), and PPO
training (``learn``) with the defaults of :func:`baselines.train.default_hyperparameters`
(or ``--batch-size`` / ``--n-epochs``, reported). The last line is a JSON object; its
``goal`` compares the best ``vector`` PPO rate with the issue's 20,000 transitions/s.

    python benchmarks/rl_throughput.py [--envs 1 2 4] [--steps 2000] [--train-steps 20480]
                                       [--torch-threads N] [--batch-size B] [--n-epochs E]
                                       [--variants vector inproc subproc] [--quick]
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
from baselines.sb3_vector import VectorAgentVecEnv
from baselines.train import default_hyperparameters
from vform_env.vector import VectorVFormationEnv

from _common import emit, parse_args, require_at_least

# One PPO rollout (n_steps = 256) and its update: the least that exercises learn().
QUICK = {"envs": [1], "steps": 100, "train_steps": 256}
VARIANTS = ("vector", "inproc", "subproc")
GOAL = 20_000  # robot transitions/s of `vform train --algo ppo` on the 2-core machine


def _venv(n: int, variant: str):
    if variant == "vector":
        vector = VectorVFormationEnv(
            "cluttered", num_envs=n, autoreset_mode="SameStep", copy=False, max_steps=500
        )
        return VectorAgentVecEnv(vector)
    fn = functools.partial(vform_env.parallel_env, "cluttered", max_steps=500)
    return make_vec_env([fn] * n, processes=variant == "subproc")


def step_rate(n: int, variant: str, steps: int) -> float:
    venv = _venv(n, variant)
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


def train_rate(n: int, variant: str, timesteps: int, overrides: dict) -> float:
    venv = _venv(n, variant)
    try:
        hyperparameters = {**default_hyperparameters("ppo"), **overrides}
        model = PPO("MlpPolicy", venv, seed=0, device="cpu", **hyperparameters)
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
    parser.add_argument("--batch-size", type=int, default=0, help="PPO minibatch (0: default)")
    parser.add_argument("--n-epochs", type=int, default=0, help="PPO epochs (0: default)")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    args = parse_args(parser, QUICK, argv)
    require_at_least(
        parser,
        args,
        {
            "--envs": 1,
            "--steps": 1,
            "--train-steps": 1,
            "--torch-threads": 0,
            "--batch-size": 0,
            "--n-epochs": 0,
        },
    )
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    overrides = {}
    if args.batch_size:
        overrides["batch_size"] = args.batch_size
    if args.n_epochs:
        overrides["n_epochs"] = args.n_epochs
    results = []
    for n in args.envs:
        for variant in args.variants:
            row = {
                "sub_envs": n,
                "variant": variant,
                "step_transitions_per_s": round(step_rate(n, variant, args.steps)),
                "ppo_transitions_per_s": round(train_rate(n, variant, args.train_steps, overrides)),
            }
            print(
                f"{n} sub-env(s), {row['variant']:<7}: "
                f"{row['step_transitions_per_s']:>7} transitions/s stepping, "
                f"{row['ppo_transitions_per_s']:>6} transitions/s training PPO"
            )
            results.append(row)
    vector = [r["ppo_transitions_per_s"] for r in results if r["variant"] == "vector"]
    best = max(vector, default=0)
    return emit(
        {
            "rows": results,
            "ppo": {**default_hyperparameters("ppo"), **overrides},
            "best_vector_ppo_transitions_per_s": best,
            "goal_transitions_per_s": GOAL,
            "goal_met": best >= GOAL,
            "steps": args.steps,
            "train_steps": args.train_steps,
            "torch_threads": torch.get_num_threads(),
            "quick": args.quick,
        }
    )


if __name__ == "__main__":
    main()
