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
from matplotlib.collections import LineCollection, PatchCollection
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


# Above this many robots a figure names none of them in its legend (one entry each would
# bury the plot): the leader and one "robots" entry stand for them.
_LEGEND_ROBOTS = 10
_MOVING_COLOUR = "tab:purple"
# Moving obstacles drawn at every V snapshot only up to this many (each is a patch).
_SNAPSHOT_MOVING = 50


def _lengths(failed_at: np.ndarray | None, n: int, steps: int, extra: int) -> np.ndarray:
    """``(n,)`` how many saved indices of each robot to draw: all ``steps + 1``, or up to
    its failure (``failed_at + extra``: 1 includes the failure pose, 0 stops before it)."""
    if failed_at is None:
        return np.full(n, steps + 1)
    failed_at = np.asarray(failed_at)
    return np.where(failed_at >= 0, failed_at + extra, steps + 1)


def _robot_lines(
    ax, xs: np.ndarray, ys: np.ndarray, lengths: np.ndarray, lw: float, autolim: bool = False
) -> None:
    """Every robot's curve (columns of ``xs``/``ys``, each cut at its length) as one
    collection, coloured as its robot (one artist, however many robots)."""
    segments = [
        np.column_stack((xs[:length, i], ys[:length, i])) for i, length in enumerate(lengths)
    ]
    colours = [_ROBOT_COLOURS(i % 10) for i in range(len(segments))]
    ax.add_collection(LineCollection(segments, colors=colours, linewidths=lw), autolim=autolim)


def _draw_moving(ax, centres: np.ndarray, radius: np.ndarray, k: int, alpha: float) -> None:
    """The moving obstacles' discs at saved index ``k``."""
    discs = [Circle((x, y), r) for (x, y), r in zip(centres[k], radius, strict=True)]
    ax.add_collection(
        PatchCollection(
            discs, facecolor=_MOVING_COLOUR, edgecolor=_MOVING_COLOUR, alpha=alpha, zorder=3
        ),
        autolim=False,
    )


def _draw_trails(ax, centres: np.ndarray, lo: int = 0, hi: int | None = None) -> None:
    """Thin lines through each moving obstacle's centres over saved indices ``lo..hi``."""
    part = centres[lo:hi]
    segments = [part[:, m] for m in range(part.shape[1])]
    ax.add_collection(
        LineCollection(segments, colors=_MOVING_COLOUR, linewidths=0.7, alpha=0.6, zorder=2),
        autolim=False,
    )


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
    *,
    moving: np.ndarray | None = None,
    moving_radius: np.ndarray | None = None,
    failed_at: np.ndarray | None = None,
    leaders: np.ndarray | None = None,
) -> Path:
    """Figure 3: map, reference, every robot's path, V snapshots, zoomed insets B1, B2.

    The insets zoom on the moments of largest formation distortion (largest spread of the
    robots around their mean), the paper's B1/B2 views. Moving obstacles (``moving``:
    ``(T + 1, M, 2)`` centres, ``moving_radius`` ``(M,)``) are drawn as thin trails with
    their disc at the end (and faintly at each snapshot); a robot that failed
    (``failed_at``, ``(N,)``, ``-1``: never) has its path end at an X and leaves the V
    snapshots after it; ``leaders`` ``(T + 1,)`` is the V's leader at each index (``None``:
    ``leader`` throughout). With more than ten robots the legend names only the leader.
    """
    poses = np.asarray(poses)
    steps, n = len(poses) - 1, poses.shape[1]
    lengths = _lengths(failed_at, n, steps, 1)
    flying = np.arange(steps + 1)[:, None] < _lengths(failed_at, n, steps, 0)
    has_moving = moving is not None and np.shape(moving)[1] > 0
    fig = Figure(figsize=(11, 11 * grid.shape[0] / max(grid.shape[1], 1) + 0.8))
    ax = fig.subplots()
    plot_map(ax, grid, extra_obstacles)
    ax.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=1, label="reference")
    if n <= _LEGEND_ROBOTS:
        for i, name in enumerate(agents):
            ax.plot(
                poses[: lengths[i], i, 0],
                poses[: lengths[i], i, 1],
                color=_ROBOT_COLOURS(i % 10),
                lw=1.2,
                label=f"{name}{' (leader)' if i == leader else ''}",
            )
    else:
        _robot_lines(ax, poses[..., 0], poses[..., 1], lengths, 0.6)
        ax.plot([], [], color="grey", lw=0.6, label=f"{n} robots")
        ax.plot(
            poses[: lengths[leader], leader, 0],
            poses[: lengths[leader], leader, 1],
            color="black",
            lw=1.4,
            label=f"{agents[leader]} (leader)",
        )
    failed = [] if failed_at is None else np.flatnonzero(np.asarray(failed_at) >= 0)
    if len(failed):
        ends = poses[np.asarray(failed_at)[failed], failed, :2]
        ax.plot(*ends.T, "x", color="tab:red", ms=9, mew=2.2, zorder=7, label="robot failed")
    if has_moving:
        moving = np.asarray(moving)
        _draw_trails(ax, moving)
        _draw_moving(ax, moving, moving_radius, steps, 0.55)
        ax.add_patch(Circle((0, 0), 0, color=_MOVING_COLOUR, label="moving obstacle"))
    leaders = np.full(steps + 1, leader) if leaders is None else np.asarray(leaders)
    picks_snap = np.linspace(0, steps, snapshots).astype(int)
    for k in picks_snap:
        _draw_v(ax, poses[k], int(leaders[k]), robot_radius, flying[k], lengths > k)
        if has_moving and k != steps and moving.shape[1] <= _SNAPSHOT_MOVING:
            _draw_moving(ax, moving, moving_radius, k, 0.18)
    points = np.where(flying[..., None], poses[:, :, :2], np.nan)
    centre_of = np.nanmean(points, axis=1, keepdims=True)
    spread = np.nanstd(np.linalg.norm(points - centre_of, axis=-1), axis=1)
    picks: list[int] = []
    for k in np.argsort(spread)[::-1]:
        if all(abs(k - p) > len(poses) // 10 for p in picks):
            picks.append(int(k))
        if len(picks) == insets:
            break
    for number, k in enumerate(sorted(picks), start=1):
        centre = centre_of[k, 0]
        inset = ax.inset_axes([0.02 + 0.26 * (number - 1), 0.70, 0.25, 0.28])
        plot_map(inset, grid, extra_obstacles)
        inset.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=0.8)
        lo = max(0, k - 60)
        shown = np.clip(lengths, lo, k + 1) - lo
        _robot_lines(inset, poses[lo:, :, 0], poses[lo:, :, 1], shown, 1.0)
        _draw_v(inset, poses[k], int(leaders[k]), robot_radius, flying[k], lengths > k)
        if has_moving:
            _draw_trails(inset, moving, lo, k + 1)
            _draw_moving(inset, moving, moving_radius, k, 0.55)
        # 12 map units across, or the whole V where it is wider (a large formation).
        half = max(6.0, 1.15 * float(np.nanmax(np.linalg.norm(points[k] - centre, axis=-1))))
        inset.set_xlim(centre[0] - half, centre[0] + half)
        inset.set_ylim(centre[1] - half, centre[1] + half)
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


def _draw_v(
    ax,
    poses: np.ndarray,
    leader: int,
    robot_radius: float,
    flying: np.ndarray | None = None,
    shown: np.ndarray | None = None,
) -> None:
    """One V snapshot: the robots ``shown`` (all by default) as discs with their heading,
    the line through the ``flying`` ones and the leader's marker."""
    n = len(poses)
    flying = np.ones(n, bool) if flying is None else np.asarray(flying)
    shown = np.ones(n, bool) if shown is None else np.asarray(shown)
    # Index order traces the V: the left branch, the leader at the apex, the right branch
    # (vform_model.formation numbers the robots so, and a re-formed V keeps the order).
    ax.plot(poses[flying, 0], poses[flying, 1], "-", color="grey", lw=0.6, alpha=0.8)
    index = np.flatnonzero(shown)
    x, y, theta = poses[index].T
    discs = [Circle((a, b), robot_radius) for a, b in zip(x, y, strict=True)]
    ax.add_collection(
        PatchCollection(discs, facecolor=[_ROBOT_COLOURS(i % 10) for i in index], zorder=4),
        autolim=False,
    )
    tips = np.stack(
        (
            np.column_stack((x, y)),
            np.column_stack(
                (x + 2 * robot_radius * np.cos(theta), y + 2 * robot_radius * np.sin(theta))
            ),
        ),
        axis=1,
    )
    ax.add_collection(LineCollection(tips, colors="black", linewidths=0.6, zorder=5), autolim=False)
    if flying[leader]:
        ax.plot(*poses[leader, :2], "k^", ms=4, zorder=6)


def plot_errors(
    path: Path,
    t: np.ndarray,
    errors: np.ndarray,
    agents: Sequence[str],
    ylabel: str,
    title: str,
    *,
    failed_at: np.ndarray | None = None,
) -> Path:
    """Figures 4 / 5: one error curve per robot over time (a failed robot's ends where it
    failed, ``failed_at``); with more than ten robots, thin unlabelled curves and their mean
    over the robots flying (the legend names none)."""
    errors = np.asarray(errors)
    steps, n = len(t) - 1, errors.shape[1]
    lengths = _lengths(failed_at, n, steps, 0)
    fig = Figure(figsize=(10, 4))
    ax = fig.subplots()
    if n <= _LEGEND_ROBOTS:
        for i, name in enumerate(agents):
            ax.plot(
                t[: lengths[i]],
                errors[: lengths[i], i],
                color=_ROBOT_COLOURS(i % 10),
                lw=1,
                label=name,
            )
        ax.legend(fontsize=8, ncol=min(len(agents), 6))
    else:
        _robot_lines(ax, np.broadcast_to(t[:, None], errors.shape), errors, lengths, 0.4, True)
        flying = np.arange(steps + 1)[:, None] < lengths
        mean = np.where(flying, errors, 0.0).sum(axis=1) / np.maximum(flying.sum(axis=1), 1)
        ax.plot(t, mean, color="black", lw=1.5, label=f"mean over the robots ({n})")
        ax.autoscale_view()
        ax.legend(fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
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
    paths, labelled by ``names`` (a robot that failed ends at an X), and the first record's
    moving obstacle trails; every record is of the same scenario."""
    first = next(iter(records.values()))
    grid = first.grid
    fig = Figure(figsize=(9, 9 * grid.shape[0] / max(grid.shape[1], 1) + 0.8))
    ax = fig.subplots()
    plot_map(ax, grid, first.extra_obstacles)
    ax.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=1, label="reference")
    if first.moving_obstacle_radius is not None and len(first.moving_obstacle_radius):
        _draw_trails(ax, first.moving_obstacles)
    for i, (spec, record) in enumerate(records.items()):
        colour = _ROBOT_COLOURS(i % 10)
        steps = len(record.poses) - 1
        lengths = _lengths(record.failed_at, record.poses.shape[1], steps, 1)
        for j in range(record.poses.shape[1]):
            leader = j == record.leader
            ax.plot(
                record.poses[: lengths[j], j, 0],
                record.poses[: lengths[j], j, 1],
                color=colour,
                lw=2.0 if leader else 0.8,
                alpha=1.0 if leader else 0.6,
                label=names[spec] if leader else None,
            )
        ends = record.poses[np.minimum(lengths, steps + 1) - 1, np.arange(len(lengths)), :2]
        failed = lengths <= steps
        ax.plot(*ends[~failed].T, "o", color=colour, ms=3)
        if failed.any():
            ax.plot(*ends[failed].T, "x", color=colour, ms=6, mew=1.8)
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
