"""Figures from saved arrays: the map and paths (Figures 2-3), errors over time (Figures 4-5),
and a comparison's bars and trajectory overlays.

Pure matplotlib on numpy arrays, through ``matplotlib.figure.Figure`` (no pyplot, so no
global backend or figure state and no screen needed); nothing here runs an env, so a run
folder can be re-plotted from ``run.npz`` alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from vform_env.gridmap import GridMap
from vform_eval.record import EpisodeRecord

__all__ = ["plot_bars", "plot_errors", "plot_map", "plot_overlay", "plot_plan", "plot_trajectories"]

_ROBOT_COLOURS = matplotlib.colormaps["tab10"]


def plot_map(ax, grid: GridMap, extra_obstacles: Sequence[Sequence[int]] = ()) -> None:
    """Draws the occupancy grid (black) and the extra obstacles (orange) on ``ax``."""
    xmin, xmax, ymin, ymax = grid.extent
    ax.imshow(
        grid.occupancy,
        origin="lower",
        extent=(xmin, xmax, ymin, ymax),
        cmap="Greys",
        vmin=0,
        vmax=1.4,
        interpolation="nearest",
    )
    res, (ox, oy) = grid.resolution, grid.origin
    for row0, col0, row1, col1 in extra_obstacles:
        ax.add_patch(
            Rectangle(
                (ox + col0 * res, oy + row0 * res),
                (col1 - col0) * res,
                (row1 - row0) * res,
                color="tab:orange",
                zorder=3,
            )
        )
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [map units]")
    ax.set_ylabel("y [map units]")


def plot_plan(
    path: Path,
    grid: GridMap,
    raw_path: np.ndarray | None,
    smooth_path: np.ndarray,
    extra_obstacles: Sequence[Sequence[int]] = (),
    title: str = "",
) -> Path:
    """The planning figure: map, raw A* path, CHOMP path, extra obstacles."""
    fig = Figure(figsize=(9, 9 * grid.shape[0] / max(grid.shape[1], 1) + 0.8))
    ax = fig.subplots()
    plot_map(ax, grid, extra_obstacles)
    if raw_path is not None:
        ax.plot(*np.asarray(raw_path).T, ":", color="tab:red", lw=1.2, label="A*")
    ax.plot(*np.asarray(smooth_path).T, "-", color="tab:blue", lw=2, label="A* + CHOMP")
    ax.plot(*smooth_path[0], "o", color="tab:green", label="start")
    ax.plot(*smooth_path[-1], "*", color="tab:green", ms=12, label="goal")
    if len(extra_obstacles):
        ax.add_patch(Rectangle((0, 0), 0, 0, color="tab:orange", label="extra obstacles"))
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def plot_trajectories(
    path: Path,
    grid: GridMap,
    reference: np.ndarray,
    poses: np.ndarray,
    agents: Sequence[str],
    leader: int,
    robot_radius: float,
    extra_obstacles: Sequence[Sequence[int]] = (),
    snapshots: int = 8,
    insets: int = 2,
) -> Path:
    """Figure 3: map, reference, every robot's path, V snapshots, zoomed insets B1, B2.

    The insets zoom on the moments of largest formation distortion (largest spread of the
    robots around their mean), the paper's B1/B2 views.
    """
    fig = Figure(figsize=(11, 11 * grid.shape[0] / max(grid.shape[1], 1) + 0.8))
    ax = fig.subplots()
    plot_map(ax, grid, extra_obstacles)
    ax.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=1, label="reference")
    for i, name in enumerate(agents):
        ax.plot(
            poses[:, i, 0],
            poses[:, i, 1],
            color=_ROBOT_COLOURS(i % 10),
            lw=1.2,
            label=f"{name}{' (leader)' if i == leader else ''}",
        )
    steps = np.linspace(0, len(poses) - 1, snapshots).astype(int)
    for k in steps:
        _draw_v(ax, poses[k], leader, robot_radius)
    spread = np.linalg.norm(
        poses[:, :, :2] - poses[:, :, :2].mean(axis=1, keepdims=True), axis=-1
    ).std(axis=1)
    picks: list[int] = []
    for k in np.argsort(spread)[::-1]:
        if all(abs(k - p) > len(poses) // 10 for p in picks):
            picks.append(int(k))
        if len(picks) == insets:
            break
    for number, k in enumerate(sorted(picks), start=1):
        centre = poses[k, :, :2].mean(axis=0)
        inset = ax.inset_axes([0.02 + 0.26 * (number - 1), 0.70, 0.25, 0.28])
        plot_map(inset, grid, extra_obstacles)
        inset.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=0.8)
        for i in range(poses.shape[1]):
            lo = max(0, k - 60)
            inset.plot(
                poses[lo : k + 1, i, 0], poses[lo : k + 1, i, 1], color=_ROBOT_COLOURS(i % 10), lw=1
            )
        _draw_v(inset, poses[k], leader, robot_radius)
        inset.set_xlim(centre[0] - 6, centre[0] + 6)
        inset.set_ylim(centre[1] - 6, centre[1] + 6)
        inset.set_xticks([])
        inset.set_yticks([])
        inset.set_xlabel("")
        inset.set_ylabel("")
        inset.set_title(f"B{number} (step {k})", fontsize=8)
        ax.annotate(f"B{number}", centre, fontsize=9, fontweight="bold")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title("Hierarchical virtual-leader DMPC: formation tracking and obstacle avoidance")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def _draw_v(ax, poses: np.ndarray, leader: int, robot_radius: float) -> None:
    # Index order traces the V: the left branch, the leader at the apex, the right branch
    # (vform_model.formation numbers the robots so).
    ax.plot(poses[:, 0], poses[:, 1], "-", color="grey", lw=0.6, alpha=0.8)
    for i, (x, y, theta) in enumerate(poses):
        ax.add_patch(Circle((x, y), robot_radius, color=_ROBOT_COLOURS(i % 10), zorder=4))
        ax.plot(
            [x, x + 2 * robot_radius * np.cos(theta)],
            [y, y + 2 * robot_radius * np.sin(theta)],
            color="black",
            lw=0.6,
            zorder=5,
        )
    ax.plot(*poses[leader, :2], "k^", ms=4, zorder=6)


def plot_errors(
    path: Path, t: np.ndarray, errors: np.ndarray, agents: Sequence[str], ylabel: str, title: str
) -> Path:
    """Figures 4 / 5: one error curve per robot over time."""
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots()
    for i, name in enumerate(agents):
        ax.plot(t, errors[:, i], color=_ROBOT_COLOURS(i % 10), lw=1, label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=min(len(agents), 6))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def plot_bars(path: Path, result: dict, key: str, label: str, names: dict[str, str]) -> Path:
    """One bar per policy of a comparison (``result``, the content of ``comparison.json``):
    the metric's mean, with its 95 % CI as the error bar; ``names`` labels the policies."""
    policies = result["policies"]
    stats = [result["aggregates"][p][key] for p in policies]
    means = [s["mean"] if s["mean"] is not None else 0.0 for s in stats]
    errors = [s["ci95"] if s["ci95"] is not None else 0.0 for s in stats]
    fig = Figure(figsize=(max(4.0, 1.2 * len(policies) + 1.5), 3.6))
    ax = fig.subplots()
    x = np.arange(len(policies))
    ax.bar(x, means, yerr=errors, capsize=4, color=[_ROBOT_COLOURS(i % 10) for i in x])
    for i, s in enumerate(stats):
        if s["mean"] is None:
            ax.annotate("n/a", (i, 0), ha="center", va="bottom")
    ax.set_xticks(x, [names[p] for p in policies], fontsize=8)
    ax.set_ylabel(label)
    ax.set_title(f"{label} — suite {result['suite']}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


def plot_overlay(
    path: Path,
    title: str,
    reference: np.ndarray,
    records: dict[str, EpisodeRecord],
    names: dict[str, str],
) -> Path:
    """The map and the ``(K, 3)`` reference path with each record's leader (thick) and robot
    paths, labelled by ``names``; every record is of the same scenario."""
    first = next(iter(records.values()))
    grid = first.grid
    fig = Figure(figsize=(9, 9 * grid.shape[0] / max(grid.shape[1], 1) + 0.8))
    ax = fig.subplots()
    plot_map(ax, grid, first.extra_obstacles)
    ax.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=1, label="reference")
    for i, (spec, record) in enumerate(records.items()):
        colour = _ROBOT_COLOURS(i % 10)
        for j in range(record.poses.shape[1]):
            leader = j == record.leader
            ax.plot(
                record.poses[:, j, 0],
                record.poses[:, j, 1],
                color=colour,
                lw=2.0 if leader else 0.8,
                alpha=1.0 if leader else 0.6,
                label=names[spec] if leader else None,
            )
        ax.plot(*record.poses[-1, :, :2].T, "o", color=colour, ms=3)
    # Short (capped) episodes cover a corner of the map: zoom on where the robots went.
    visited = np.concatenate([r.poses[:, :, :2].reshape(-1, 2) for r in records.values()])
    if len(visited):
        xmin, xmax, ymin, ymax = grid.extent
        low, high = visited.min(axis=0) - 5.0, visited.max(axis=0) + 5.0
        ax.set_xlim(max(xmin, low[0]), min(xmax, high[0]))
        ax.set_ylim(max(ymin, low[1]), min(ymax, high[1]))
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
