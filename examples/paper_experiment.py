"""The paper's experiment through the Python API: scenario -> env -> DMPCPolicy -> metrics.

The same job as ``vform run --scenario paper --policy dmpc --out runs/paper``, for users who
script instead of using the command line:

    python examples/paper_experiment.py --out runs/paper_api [--max-steps 300] [--robots 5]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import vform_env
from controllers import DMPCConfig
from controllers.policy import DMPCPolicy
from vform_env import scenarios
from vform_eval.rollout import record_episode
from vform_eval.run_folder import save_run
from vform_eval.safe_output import check_output_folder
from vform_model.formation import FormationSpec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/paper_api"))
    parser.add_argument("--max-steps", type=int, default=None, help="cap the episode length")
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    # Before the episode: refuse an --out that is not a vform run folder (or not writable).
    check_output_folder(args.out, overwrite=True)

    # 1. The scenario: the paper's map, A* + CHOMP path and four extra obstacles.
    scenario = scenarios.get_scenario("paper", args.seed, FormationSpec(args.robots))
    # 2. The env, with Table 1's measurement noise on.
    overrides = {"noise": True, "max_steps": args.max_steps}  # None: the reference's duration
    env = vform_env.parallel_env(scenario, **overrides)
    # 3. The reference policy: Table 1's parameters, our compiled SQP.
    policy = DMPCPolicy.from_env(env, DMPCConfig(solver="sqp"))
    # 4. One episode, recorded as arrays, then scored.
    record = record_episode(env, policy, seed=args.seed, progress=True)
    metrics = record.metrics()
    for agent, row in metrics["robots"].items():
        print(
            f"{agent}: avg position error {row['pos_error']['avg']:.4f}, "
            f"max {row['pos_error']['max']:.4f}, collisions {row['collisions']}"
        )
    print(
        f"goal reached: {metrics['goal_reached']}, mean solve time "
        f"{1e6 * metrics['solver']['mean_solve_s']:.1f} us"
    )
    # 5. The run folder: run.npz, metrics.json, Table 2 / Table 3, Figures 3-5.
    save_run(record, args.out, overwrite=True)
    print(json.dumps({"out": str(args.out), "goal_reached": metrics["goal_reached"]}))


if __name__ == "__main__":
    main()
