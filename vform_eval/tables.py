"""The paper's Table 2 and Table 3 as markdown, beside the paper's own numbers.

This module owns the paper's published values (:data:`PAPER_TABLE2`, :data:`PAPER_TABLE3`)
and their layout; the numbers of a run come from its ``metrics.json``
(:meth:`vform_eval.record.EpisodeRecord.metrics`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PAPER_TABLE2", "PAPER_TABLE3", "role_names", "table2_markdown", "table3_markdown"]

# The paper's Table 2 (leader, then F1..F4) and Table 3, for side-by-side reading.
PAPER_TABLE2 = {
    "Leader": (0.0227, 4.5327, 0.4284, -32.0948, 68.2998, 1.1102),
    "F1": (0.0009, 2.1725, 0.2064, -14.0287, 27.1414, 0.5154),
    "F2": (0.0066, 3.4554, 0.2941, -30.0047, 48.8564, 0.3915),
    "F3": (0.0305, 5.5310, 0.5606, -33.8092, 73.4396, 1.2931),
    "F4": (0.0058, 2.5944, 0.3350, -37.3614, 31.1505, -0.6190),
}
PAPER_TABLE3 = {
    "mean_solve_s": 0.009835,
    "max_solve_s": 0.048408,
    "std_solve_s": 0.004150,
    "peak_mean_solve_s": 0.035190,
    "peak_step": 1031,
    "mean_cycle_s": 0.051994,
}


def role_names(layer: np.ndarray, branch: np.ndarray) -> list[str]:
    """The paper's labels: ``Leader`` and ``F1..F{N-1}``.

    The paper does not say which follower is which ``F``; its text says robot 1 "serves as
    a virtual leader", i.e. sits in the first layer, so followers are numbered by layer and,
    within a layer, left branch first: for five robots F1 = robot_1, F2 = robot_3 (first
    layer), F3 = robot_0, F4 = robot_4 (second layer).
    """
    order = sorted(
        (i for i in range(len(layer)) if layer[i] > 0), key=lambda i: (layer[i], -branch[i])
    )
    names = ["Leader"] * len(layer)
    for number, robot in enumerate(order, start=1):
        names[robot] = f"F{number}"
    return names


def table2_markdown(metrics: dict, agents: list[str], roles: list[str]) -> str:
    """Table 2: min / max / avg position and heading error per robot."""
    lines = [
        "# Table 2 — position and heading errors (true state)",
        "",
        "| Robot | Role | Min pos error | Max pos error | Avg pos error | Min heading error [deg]"
        " | Max heading error [deg] | Avg heading error [deg] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, role in zip(agents, roles, strict=True):
        row = metrics["robots"][name]
        p, h = row["pos_error"], row["heading_error_deg"]
        lines.append(
            f"| {name} | {role} | {p['min']:.4f} | {p['max']:.4f} | {p['avg']:.4f} | "
            f"{h['min']:.4f} | {h['max']:.4f} | {h['avg']:.4f} |"
        )
    if len(agents) == len(PAPER_TABLE2):
        lines += [
            "",
            "The paper's Table 2, for comparison:",
            "",
            "| Role | Min pos | Max pos | Avg pos | Min heading | Max heading | Avg heading |",
            "|---|---|---|---|---|---|---|",
        ]
        for role, values in PAPER_TABLE2.items():
            lines.append(f"| {role} | " + " | ".join(f"{v:.4f}" for v in values) + " |")
    return "\n".join(lines) + "\n"


def table3_markdown(metrics: dict) -> str:
    """Table 3: solver statistics beside the paper's."""
    solver = metrics.get("solver", {})
    rows = [
        ("Mean solve time per robot [s]", "mean_solve_s"),
        ("Max solve time per robot [s]", "max_solve_s"),
        ("Std deviation [s]", "std_solve_s"),
        ("Peak mean time over robots [s]", "peak_mean_solve_s"),
        ("Step of the peak", "peak_step"),
        ("Mean total DMPC cycle time [s]", "mean_cycle_s"),
    ]
    lines = [
        "# Table 3 — solver statistics",
        "",
        "| Statistic | This run | Paper |",
        "|---|---|---|",
    ]
    for label, key in rows:
        ours = solver.get(key)
        fmt = (lambda v: f"{v}") if key == "peak_step" else (lambda v: f"{v:.6f}")
        lines.append(
            f"| {label} | {'n/a' if ours is None else fmt(ours)} | {fmt(PAPER_TABLE3[key])} |"
        )
    return "\n".join(lines) + "\n"
