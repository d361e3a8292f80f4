"""How large each reward term is, and how it spreads, under three policies on ``paper``.

    python studies/reward_terms.py --out docs/results/data/reward_terms.json

For each reward (``paper``, the DMPC's stage cost; ``learning``, v2's bounded terms) and
each policy (``random``, ``pf``, ``dmpc``, or those ``--policies`` names), one whole episode
of ``paper`` (seed 0, the paper's noise) is driven by the policy and every robot's
``reward_<term>`` infos are kept at every step. The JSON holds, per (reward, policy, term):
the mean, standard deviation, median, 99th percentile and maximum of the weighted term (what
it adds to the cost), and the same of the whole per-step cost (minus the reward). It prints
one markdown table per reward. What the policies do does not depend on the reward (none of
them reads it), so the two rewards are measured on the same trajectories.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
from pathlib import Path

import numpy as np

import vform_env
from vform_env.rewards import REWARD_TERMS
from vform_eval.policies import make_policy

POLICIES = ("random", "pf", "dmpc")


def _stats(values: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(values.mean()),
        "std": float(values.std()),
        "median": float(np.median(values)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }


def measure(reward: str, policy: str, seed: int = 0, max_steps: int | None = None) -> dict:
    """One episode of ``paper``: per term, the statistics of its weighted value per
    robot-step, and of the per-step reward."""
    env = vform_env.parallel_env("paper", reward=reward, max_steps=max_steps)
    terms = REWARD_TERMS[reward]
    weights = np.array([getattr(env.config, t) for t in terms])
    driver = make_policy(policy, env, seed=seed)
    observations, infos = env.reset(seed=seed)
    driver.reset()
    rows, rewards = [], []
    while env.agents:
        actions = driver.act(observations, infos)
        observations, step_rewards, _, _, infos = env.step(actions)
        for agent, info in infos.items():
            rows.append([info[f"reward_{t}"] for t in terms])
            rewards.append(step_rewards[agent])
    weighted = np.array(rows) * weights
    out = {t: _stats(weighted[:, k]) for k, t in enumerate(terms)}
    out["cost"] = _stats(-np.array(rewards))  # minus the reward: every entry is a cost
    out["robot_steps"] = len(rows)
    return out


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write")
    parser.add_argument("--max-steps", type=int, default=None, help="cap the episodes")
    parser.add_argument(
        "--policies",
        default=",".join(POLICIES),
        help="comma-separated policy specs (a trained one as ppo:RUN)",
    )
    args = parser.parse_args()
    policies = args.policies.split(",")
    result = {
        "command": "python studies/reward_terms.py"
        + ("" if args.max_steps is None else f" --max-steps {args.max_steps}")
        + ("" if policies == list(POLICIES) else f" --policies {args.policies}"),
        "commit": _commit(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "scenario": "paper",
        "seed": 0,
        "rewards": {
            reward: {p: measure(reward, p, max_steps=args.max_steps) for p in policies}
            for reward in REWARD_TERMS
        },
    }
    for reward, by_policy in result["rewards"].items():
        print(f"\n{reward} reward (weighted terms per robot-step: mean / p99 / max)\n")
        terms = [*REWARD_TERMS[reward], "cost"]
        print("| policy | " + " | ".join(terms) + " |")
        print("|---" * (len(terms) + 1) + "|")
        for policy, stats in by_policy.items():
            cells = [
                f"{stats[t]['mean']:.3g} / {stats[t]['p99']:.3g} / {stats[t]['max']:.3g}"
                for t in terms
            ]
            print(f"| {policy} | " + " | ".join(cells) + " |")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
