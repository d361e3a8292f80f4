"""How far trained policies carry: scenarios and seeds that training never saw.

    python studies/held_out.py --policies dmpc,ppo:runs/ppo_s0 --out runs/held_out_ppo_s0

The `standard` suite that ``vform train --suite standard`` trains on holds seeds 0-2 of
`paper`, `open`, `corridor`, `forest`, `maze` and seed 0 of `warehouse`. The held-out
entries here are new layouts of a family it trained on (`forest` seeds 10-14: the seed
places the trees), the trained `maze` under unseen seeds (10-12: its walls are fixed, so
only the noise is new), and two families it never saw (`cluttered` seeds 0-2, one map, and
`field` seeds 0-1, a map per seed). They are scored by :func:`vform_eval.compare.compare` (the
scoring of ``vform compare``; ``comparison.json`` in ``--out``, its suite named
``held-out``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from vform_env import scenarios
from vform_env.suites import SuiteEntry
from vform_eval.compare import compare

HELD_OUT = (
    *(("forest", s) for s in range(10, 15)),
    *(("maze", s) for s in range(10, 13)),
    *(("cluttered", s) for s in range(3)),
    *(("field", s) for s in range(2)),
)
"""``(scenario, seed)`` of every held-out entry."""


def entries() -> list[SuiteEntry]:
    """The held-out entries, each with its scenario's content hash."""
    return [
        SuiteEntry(name, seed, scenarios.get_scenario(name, seed=seed).content_hash())
        for name, seed in HELD_OUT
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", required=True, help="comma-separated policy specs")
    parser.add_argument("--out", type=Path, required=True, help="comparison folder to create")
    args = parser.parse_args()
    compare(
        entries(),
        args.policies.split(","),
        out=args.out,
        plots=False,
        progress=True,
        name="held-out",
        command=shlex.join(["python", "studies/held_out.py", *sys.argv[1:]]),
    )


if __name__ == "__main__":
    main()
