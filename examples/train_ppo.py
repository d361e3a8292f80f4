"""Train PPO with one policy shared by every robot, save it, reload it, evaluate it.

The default budget is tiny (a minute's worth of CPU is 100k+ transitions); raise
``--timesteps`` for a policy that actually keeps the V (see the README's RL section).

    python examples/train_ppo.py --timesteps 20000 --out /tmp/vform_ppo
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import vform_env
from baselines.train import train
from vform_eval.policies import make_policy
from vform_eval.rollout import record_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="open")
    parser.add_argument("--timesteps", type=int, default=5_000, help="robot transitions")
    parser.add_argument("--envs", type=int, default=1, help="sub-envs")
    parser.add_argument("--max-steps", type=int, default=200, help="training episode cap")
    parser.add_argument("--eval-steps", type=int, default=150, help="evaluation episode cap")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("/tmp/vform_ppo"))
    args = parser.parse_args()

    # 1. Train: every robot is a slot of the same PPO policy (parameter sharing).
    result = train(
        "ppo",
        args.scenario,
        args.timesteps,
        seed=args.seed,
        out_dir=args.out,
        n_envs=args.envs,
        max_steps=args.max_steps,
        overwrite=True,
        progress=False,
    )
    print(f"trained {result.summary['num_timesteps']} transitions in "
          f"{result.summary['wall_time_s']:.1f} s -> {result.model_path}")  # fmt: skip

    # 2. Reload it the way `vform compare` does, and run one scored episode.
    env = vform_env.parallel_env(args.scenario, max_steps=args.eval_steps)
    policy = make_policy(f"ppo:{result.model_path}", env)
    record = record_episode(env, policy, seed=args.seed)
    metrics = record.metrics()
    print(
        json.dumps(
            {
                "steps": metrics["steps"],
                "mean_pos_error": round(metrics["mean_pos_error"], 4),
                "collisions": metrics["collisions"],
                "mean_reward": round(float(record.rewards.mean()), 4),
            }
        )
    )


if __name__ == "__main__":
    main()
