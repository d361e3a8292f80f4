"""Learning curves: every checkpoint of training runs, scored on a suite like any policy.

    python studies/learning_curves.py runs/ppo_s0 runs/ppo_s1 runs/ppo_s2 \\
        --suite standard --json docs/results/data/curves_ppo.json \\
        --png docs/results/figures/curves_ppo.png

Each run folder (``vform train --out``) holds ``checkpoints/ALGO_<transitions>_steps.zip``
and ``model.zip``; each is run through :func:`vform_eval.compare.compare` (one episode per
suite entry, the scoring of ``vform compare``), and its goals, collisions per episode and
mean position error are kept against the transitions it had trained on. They also go to
the run's TensorBoard logs (``RUN/tb/eval``: ``eval/goals``, ``eval/collisions``,
``eval/mean_pos_error``). The JSON records the command, commit, date and machine; the PNG
draws one line per run and metric, with the mean over runs and its 95 % confidence band
(Student t) where the runs share a checkpoint.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats
from torch.utils.tensorboard import SummaryWriter

from vform_eval.compare import compare

_CHECKPOINT = re.compile(r"^(?P<algo>[a-z0-9]+)_(?P<steps>\d+)_steps\.zip$")
METRICS = (
    ("goals", "goals reached"),
    ("collisions", "collisions per episode"),
    ("mean_pos_error", "mean position error [map units]"),
)


def checkpoints(run: Path) -> list[tuple[int, Path, str]]:
    """``(transitions, model file, kind)`` of every checkpoint of ``run`` and its final
    model, in training order."""
    summary = json.loads((run / "train.json").read_text())
    kind = summary["algo"]
    found = []
    for path in sorted((run / "checkpoints").glob("*_steps.zip")):
        match = _CHECKPOINT.match(path.name)
        if match:
            found.append((int(match["steps"]), path, kind))
    final = int(summary["num_timesteps"])
    if not found or found[-1][0] != final:
        found.append((final, run / "model.zip", kind))
    return sorted(found)


def score(kind: str, model: Path, suite: str, options: dict) -> dict:
    """Goals, collisions per episode and mean position error of one model on ``suite``."""
    result = compare(suite, [f"{kind}:{model}"], plots=False, overrides=options or None)
    aggregate = next(iter(result["aggregates"].values()))
    entries = len(result["rows"])
    return {
        "goals": round(aggregate["goal_reached"]["mean"] * entries),
        "entries": entries,
        "collisions": aggregate["collisions"]["mean"],
        "mean_pos_error": aggregate["mean_pos_error"]["mean"],
    }


def scored(folder: Path, policy: str, suite: str) -> dict:
    """:func:`score`'s numbers for ``policy`` from the rows of the comparison ``folder``."""
    result = json.loads((folder / "comparison.json").read_text())
    if result["suite"] != suite or policy not in result["policies"]:
        raise SystemExit(f"{folder} holds no {suite} rows of {policy}")
    rows = [r for r in result["rows"] if r["policy"] == policy]
    return {
        "goals": sum(bool(r["goal_reached"]) for r in rows),
        "entries": len(rows),
        "collisions": sum(r["collisions"] for r in rows) / len(rows),
        "mean_pos_error": sum(r["mean_pos_error"] for r in rows) / len(rows),
    }


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def plot(curves: dict[str, list[dict]], path: Path, title: str) -> None:
    """One panel per metric: each run's curve, and the mean with its 95 % band."""
    fig, axes = plt.subplots(1, len(METRICS), figsize=(5 * len(METRICS), 3.8))
    for ax, (key, label) in zip(axes, METRICS, strict=True):
        for run, points in curves.items():
            x = [p["transitions"] / 1e6 for p in points]
            ax.plot(x, [p[key] for p in points], alpha=0.5, lw=1, label=Path(run).name)
        shared = sorted(set.intersection(*({p["transitions"] for p in v} for v in curves.values())))
        if len(curves) > 1 and shared:
            values = np.array(
                [
                    [next(p[key] for p in v if p["transitions"] == t) for t in shared]
                    for v in curves.values()
                ]
            )
            mean = values.mean(axis=0)
            half = (
                stats.t.ppf(0.975, len(values) - 1)
                * values.std(axis=0, ddof=1)
                / np.sqrt(len(values))
            )
            x = np.array(shared) / 1e6
            ax.plot(x, mean, color="black", lw=2, label="mean")
            ax.fill_between(x, mean - half, mean + half, color="black", alpha=0.15)
        ax.set_xlabel("robot transitions [millions]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="training folders")
    parser.add_argument("--suite", default="standard")
    parser.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="K",
        help="score every K-th checkpoint (and always the final model)",
    )
    parser.add_argument(
        "--final",
        nargs="+",
        type=Path,
        default=None,
        metavar="CMP",
        help="one `vform compare --out` folder per run, in the runs' order, whose rows of the "
        "run's final model are its last point (instead of scoring it again)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="env options of the evaluation (those the runs were trained with)",
    )
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--png", type=Path, default=None)
    parser.add_argument("--title", default="learning curves")
    args = parser.parse_args()
    options = {}
    for item in args.set:
        key, _, value = item.partition("=")
        options[key] = json.loads(value) if value[:1] in "[{0123456789-tfn" else value
    if args.final is not None and len(args.final) != len(args.runs):
        parser.error(f"--final gives {len(args.final)} folders for {len(args.runs)} runs")
    curves: dict[str, list[dict]] = {}
    for k, run in enumerate(args.runs):
        points = []
        found = checkpoints(run)
        kept = [c for i, c in enumerate(found) if (i + 1) % args.every == 0 or c == found[-1]]
        if len(kept) > 1 and kept[-2][0] >= 0.98 * kept[-1][0]:
            del kept[-2]  # a checkpoint of (nearly) the final model's transitions
        for transitions, model, kind in kept:
            if args.final is not None and (transitions, model, kind) == found[-1]:
                result = scored(args.final[k], f"{kind}:{run}", args.suite)
            else:
                result = score(kind, model, args.suite, options)
            points.append({"transitions": transitions, **result})
            print(json.dumps({"run": str(run), "transitions": transitions, **result}), flush=True)
        curves[str(run)] = points
        writer = SummaryWriter(str(run / "tb" / "eval"))
        for point in points:
            for key, _ in METRICS:
                writer.add_scalar(f"eval/{key}", point[key], point["transitions"])
        writer.close()
    record = {
        "command": " ".join(["python", *sys.argv]),
        "commit": _commit(),
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {platform.python_version()}",
        "suite": args.suite,
        "curves": curves,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=1) + "\n")
    if args.png is not None:
        plot(curves, args.png, args.title)


if __name__ == "__main__":
    main()
