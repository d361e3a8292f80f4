"""The training diagnostics a run logged to TensorBoard, as JSON: value loss, explained
variance, the return and the training envs' contacts, against transitions.

    python studies/tb_scalars.py runs/ppo_s0 --json docs/results/data/tb_ppo_s0.json

Reads every event file under ``RUN/tb`` (SB3's ``train/value_loss``,
``train/explained_variance``, ``rollout/ep_rew_mean``, ``train/std``; vform's
``train_env/*``; MAPPO's ``train/*``) and keeps, per tag, the ``(step, value)`` pairs and a
summary: the first and last values, and the mean over the last fifth of training.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

TAGS = (
    "train/value_loss",
    "train/explained_variance",
    "train/std",
    "train/entropy_loss",
    "train/entropy",
    "rollout/ep_rew_mean",
    "rollout/ep_len_mean",
    "rollout/reward_mean",
    "train_env/contacts_per_1k_robot_steps",
    "train_env/contacts_total",
    "train_env/goal_rate",
)


def scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every tag of :data:`TAGS` found under ``run/tb``: its ``(step, value)`` pairs."""
    out: dict[str, list[tuple[int, float]]] = {}
    for events in sorted((run / "tb").rglob("events.out.tfevents.*")):
        if events.parent.name == "eval":
            continue
        accumulator = EventAccumulator(str(events.parent), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in accumulator.Tags().get("scalars", []):
            if tag in TAGS:
                out.setdefault(tag, []).extend((e.step, e.value) for e in accumulator.Scalars(tag))
    return {tag: sorted(set(points)) for tag, points in out.items()}


def summary(points: list[tuple[int, float]]) -> dict[str, float]:
    values = [v for _, v in points]
    tail = values[-max(1, len(values) // 5) :]
    return {"first": values[0], "last": values[-1], "last_fifth_mean": sum(tail) / len(tail)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    found = scalars(args.run)
    record = {
        "command": f"python studies/tb_scalars.py {args.run} --json {args.json}",
        "run": str(args.run),
        "tags": {tag: {"summary": summary(p), "points": p} for tag, p in found.items()},
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=1) + "\n")
    for tag, item in record["tags"].items():
        print(tag, {k: round(v, 4) for k, v in item["summary"].items()})


if __name__ == "__main__":
    main()
