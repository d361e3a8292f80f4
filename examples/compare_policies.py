"""Compare the DMPC, the potential-field controller, random actions (and a saved PPO) on the
smoke suite, scored by the same code; writes tables and plots.

    python examples/compare_policies.py --out /tmp/vform_compare
    python examples/compare_policies.py --ppo /tmp/vform_ppo/model.zip --out /tmp/vform_compare
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vform_eval.compare import compare


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="smoke")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per suite entry")
    parser.add_argument("--max-steps", type=int, default=None, help="cap on episode length")
    parser.add_argument("--ppo", type=Path, default=None, help="a saved PPO model.zip")
    parser.add_argument("--out", type=Path, default=Path("/tmp/vform_compare"))
    args = parser.parse_args()

    policies = ["dmpc", "pf", "random"]
    if args.ppo is not None:
        policies.insert(1, f"ppo:{args.ppo}")
    result = compare(
        args.suite,
        policies,
        episodes=args.episodes,
        out=args.out,
        max_steps=args.max_steps,
        overwrite=True,
    )
    print(f"{'policy':<12} {'pos error':>10} {'collisions':>11} {'goal rate':>10}")
    for policy in policies:
        agg = result["aggregates"][policy]
        print(
            f"{policy[:12]:<12} {agg['mean_pos_error']['mean']:>10.4f} "
            f"{agg['collisions']['mean']:>11.2f} {agg['goal_reached']['mean']:>10.2f}"
        )
    print(f"tables and plots in {args.out}")


if __name__ == "__main__":
    main()
