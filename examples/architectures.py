"""The MPC architectures compared (``dmpc``, ``dmpc-jacobi``, ``dmpc-flat``, ``cmpc``): the
size study on ``open`` and the README figures from ``vform compare`` folders.

    python examples/architectures.py size --out runs/arch_size/open.json
    python examples/architectures.py size --scenario paper --robots 5 \\
        --out runs/arch_size/paper.json
    python examples/architectures.py figures --standard runs/arch_standard --hard runs/arch_hard \\
        --size runs/arch_size/open.json runs/arch_size/paper.json --figures docs/figures

``size`` runs one episode per (N, architecture) on ``open`` (the scenario built for the V of
N, as ``vform run --robots N`` does) and records, besides the comparison's metrics, each
architecture's traffic per step (:func:`controllers.architectures.traffic_of`: messages,
communication rounds, solve phases, critical-path compute) and where the error sits along
the V: per layer, the error to the virtual-leader target (what the env scores) and the
*shape* error to the slot in the physical leader's frame (what the V looks like). ``figures``
draws ``architectures_*.png`` from those files; ``--markdown`` prints the README tables.
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

import vform_env
from controllers.architectures import ARCHITECTURES, traffic_of
from vform_env import scenarios
from vform_eval.map_task import formation_for
from vform_eval.policies import make_policy
from vform_eval.rollout import record_episode
from vform_io.paths import write_file_atomically, write_text_atomically

matplotlib.use("Agg")  # files only

COLORS = {
    "dmpc": "tab:blue",
    "dmpc-jacobi": "tab:orange",
    "dmpc-flat": "tab:green",
    "cmpc": "tab:red",
}


def layer_errors(record, formation) -> dict[str, list[float]]:
    """Per layer (0 = leader), the mean over robots and flying steps of the error to the
    virtual-leader target and of the shape error to the slot in the leader's frame."""
    poses, targets = record.poses, record.targets
    slots = np.stack([formation.slot_poses(p[formation.leader]) for p in poses])
    to_target = np.linalg.norm(poses[..., :2] - targets[..., :2], axis=-1)
    to_slot = np.linalg.norm(poses[..., :2] - slots[..., :2], axis=-1)
    layers = np.asarray(formation.layer)
    out = {"virtual_leader": [], "shape": []}
    for k in range(int(layers.max()) + 1):
        out["virtual_leader"].append(float(to_target[1:, layers == k].mean()))
        out["shape"].append(float(to_slot[1:, layers == k].mean()))
    return out


def size_study(
    name: str, robots: list[int], policies: list[str], seed: int, max_steps: int | None
) -> list:
    rows = []
    for n in robots:
        options = {"num_robots": n}
        scenario = scenarios.get_scenario(name, seed, formation_for(options))
        for spec in policies:
            env = vform_env.parallel_env(scenario, num_robots=n, max_steps=max_steps)
            policy = make_policy(spec, env)
            start = time.perf_counter()
            record = record_episode(env, policy, seed=seed)
            wall = time.perf_counter() - start
            m = record.metrics()
            row = {
                "scenario": name,
                "robots": n,
                "policy": spec,
                "steps": m["steps"],
                "wall_s": wall,
                "mean_pos_error": m["mean_pos_error"],
                "max_pos_error": max(r["pos_error"]["max"] for r in m["robots"].values()),
                "collisions": m["collisions"],
                "goal_reached": bool(m["goal_reached"]),
                "time_to_goal_s": m["time_to_goal_s"],
                "compute_time_per_step_s": m["compute_time_per_step_s"],
                **(traffic_of(policy) or {}),
                "layers": layer_errors(record, env.formation),
            }
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "layers"}), flush=True)
    return rows


def _save(fig, path: Path) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_file_atomically(path, lambda temporary: temporary.write_bytes(buffer.getvalue()))


def _suite_bars(result: dict, path: Path, title: str) -> None:
    """Position error, collisions, goal rate and compute per step, one bar per policy."""
    policies = result["policies"]
    keys = (
        ("mean_pos_error", "mean position error"),
        ("collisions", "collisions / episode"),
        ("goal_reached", "goal rate"),
        ("compute_time_per_step_s", "compute / step [ms]"),
    )
    fig, axes = plt.subplots(1, len(keys), figsize=(13, 3.2))
    for ax, (key, label) in zip(axes, keys, strict=True):
        scale = 1e3 if key.endswith("_s") else 1.0
        means = [result["aggregates"][p][key]["mean"] * scale for p in policies]
        half = [(result["aggregates"][p][key]["ci95"] or 0.0) * scale for p in policies]
        ax.bar(policies, means, yerr=half, color=[COLORS.get(p, "grey") for p in policies])
        if key.endswith("_s"):
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
        ax.set_title(label, fontsize=10)
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def _per_entry(result: dict, path: Path, key: str, label: str, title: str) -> None:
    """``key`` per suite entry (mean over its seeds), one bar group per entry."""
    policies = result["policies"]
    entries = list(result["per_entry"][policies[0]])
    names = sorted(
        {e.rsplit("/", 1)[0] for e in entries}, key=[e.rsplit("/", 1)[0] for e in entries].index
    )
    fig, ax = plt.subplots(figsize=(11, 3.4))
    width = 0.8 / len(policies)
    for k, p in enumerate(policies):
        values = []
        for name in names:
            rows = [
                r[key]
                for r in result["rows"]
                if r["policy"] == p and r["entry"].rsplit("/", 1)[0] == name
            ]
            values.append(float(np.mean(rows)) if rows else np.nan)
        ax.bar(np.arange(len(names)) + k * width, values, width, label=p, color=COLORS.get(p))
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=20, fontsize=8)
    ax.set_ylabel(label)
    if key == "collisions":  # a few per episode beside a hundred
        ax.set_yscale("symlog", linthresh=1.0)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _size_figures(rows: list, folder: Path) -> None:
    policies = [p for p in ARCHITECTURES if any(r["policy"] == p for r in rows)]
    scenario = rows[0].get("scenario", "open")
    if len({r["robots"] for r in rows}) > 1:
        _scaling(rows, policies, scenario, folder)
    _layers(rows, policies, scenario, folder)


def _scaling(rows: list, policies: list[str], scenario: str, folder: Path) -> None:
    panels = (
        ("mean_pos_error", "mean position error (virtual leader)", 1.0, False),
        ("compute_time_per_step_s", "compute per step [ms]", 1e3, True),
        ("latency_per_step_s", "critical path per step [ms]", 1e3, True),
        ("rounds_per_step", "communication rounds / step", 1.0, False),
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(14, 3.3))
    for ax, (key, label, scale, log) in zip(axes, panels, strict=True):
        for p in policies:
            mine = sorted((r for r in rows if r["policy"] == p), key=lambda r: r["robots"])
            ax.plot(
                [r["robots"] for r in mine],
                [r[key] * scale for r in mine],
                "o-",
                label=p,
                color=COLORS[p],
            )
        ax.set_xlabel("robots N")
        ax.set_title(label, fontsize=10)
        if log:
            ax.set_yscale("log")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"size study on {scenario} (one episode per N)")
    fig.tight_layout()
    _save(fig, folder / "architectures_size.png")


def _layers(rows: list, policies: list[str], scenario: str, folder: Path) -> None:
    largest = max(r["robots"] for r in rows)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
    for ax, kind, label in (
        (axes[0], "virtual_leader", "error to the virtual-leader target"),
        (axes[1], "shape", "shape error: slot in the leader's frame"),
    ):
        for p in policies:
            row = next(r for r in rows if r["policy"] == p and r["robots"] == largest)
            values = row["layers"][kind]
            ax.plot(range(len(values)), values, "o-", label=p, color=COLORS[p], markersize=3)
        ax.set_xlabel("layer (0 = leader)")
        ax.set_ylabel("mean error [map units]")
        ax.set_title(f"{label}, {scenario}, N = {largest}", fontsize=9)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    _save(fig, folder / f"architectures_layers_{scenario}.png")


def figures(standard: Path | None, hard: Path | None, size: list[Path], folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, source in (("standard", standard), ("hard", hard)):
        if source is None:
            continue
        result = json.loads((source / "comparison.json").read_text())
        _suite_bars(result, folder / f"architectures_{name}.png", f"{name} suite")
        per_entry = [("mean_pos_error", "mean position error")]
        if name == "hard":  # the standard suite's collisions are (nearly) all zero
            per_entry.append(("collisions", "collisions"))
        for key, label in per_entry:
            _per_entry(
                result,
                folder / f"architectures_{name}_{key}.png",
                key,
                label,
                f"{name} suite: {label} per entry (mean over seeds)",
            )
    for path in size:
        _size_figures(json.loads(path.read_text())["rows"], folder)


def _cell(agg: dict, key: str, scale: float = 1.0, digits: int = 3) -> str:
    value = agg[key]
    if value["mean"] is None:
        return "-"
    half = value["ci95"]
    text = f"{value['mean'] * scale:.{digits}f}"
    return text if half is None else f"{text} ± {half * scale:.{digits}f}"


def markdown(standard: Path | None, hard: Path | None, size: list[Path]) -> str:
    lines = []
    for name, source in (("standard", standard), ("hard", hard)):
        if source is None:
            continue
        result = json.loads((source / "comparison.json").read_text())
        lines += [
            f"**{name}** ({len(result['entries'])} episodes per policy)",
            "",
            "| policy | mean pos error | max pos error | collisions | goal rate "
            "| compute / step [ms] |",
            "|---|---|---|---|---|---|",
        ]
        for p in result["policies"]:
            agg = result["aggregates"][p]
            goals = sum(r["goal_reached"] for r in result["rows"] if r["policy"] == p)
            total = sum(1 for r in result["rows"] if r["policy"] == p)
            lines.append(
                f"| `{p}` | {_cell(agg, 'mean_pos_error')} | {_cell(agg, 'max_pos_error')} | "
                f"{_cell(agg, 'collisions', digits=2)} | {goals}/{total} | "
                f"{_cell(agg, 'compute_time_per_step_s', 1e3, 2)} |"
            )
        lines.append("")
    for path in size:
        lines += [
            "| scenario | N | policy | mean pos error | shape error, last layer | collisions "
            "| goal | compute / step [ms] | critical path [ms] | messages / step | rounds / step |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in json.loads(path.read_text())["rows"]:
            lines.append(
                f"| {r.get('scenario', 'open')} | {r['robots']} | `{r['policy']}` | "
                f"{r['mean_pos_error']:.3f} | "
                f"{r['layers']['shape'][-1]:.3f} | {r['collisions']} | "
                f"{'yes' if r['goal_reached'] else 'no'} | "
                f"{r['compute_time_per_step_s'] * 1e3:.2f} | "
                f"{r['latency_per_step_s'] * 1e3:.3f} | {r['messages_per_step']:.0f} | "
                f"{r['rounds_per_step']:.0f} |"
            )
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    size = commands.add_parser("size", help="the size study (one episode per N and policy)")
    size.add_argument("--scenario", default="open")
    size.add_argument("--robots", type=int, nargs="+", default=[5, 11, 21, 51])
    size.add_argument("--policies", default=",".join(ARCHITECTURES))
    size.add_argument("--seed", type=int, default=0)
    size.add_argument("--max-steps", type=int, default=None)
    size.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    size.add_argument("--overwrite", action="store_true")
    draw = commands.add_parser("figures", help="the figures and tables")
    for flag in ("--standard", "--hard"):
        draw.add_argument(flag, type=Path, default=None, help="a vform compare folder")
    draw.add_argument("--size", type=Path, nargs="*", default=[], help="size studies' JSON")
    draw.add_argument("--figures", type=Path, default=Path("docs/figures"))
    draw.add_argument("--markdown", action="store_true", help="print the README tables")
    args = parser.parse_args()
    if args.command == "size":
        policies = [p.strip() for p in args.policies.split(",") if p.strip()]
        start = time.perf_counter()
        rows = size_study(args.scenario, args.robots, policies, args.seed, args.max_steps)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "scenario": args.scenario,
            "seed": args.seed,
            "rows": rows,
            "wall_s": time.perf_counter() - start,
        }
        write_text_atomically(args.out, json.dumps(record, indent=1) + "\n", args.overwrite)
        return
    figures(args.standard, args.hard, args.size, args.figures)
    if args.markdown:
        print(markdown(args.standard, args.hard, args.size))


if __name__ == "__main__":
    main()
