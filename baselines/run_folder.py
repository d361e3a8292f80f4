"""A run folder: ``run.npz``, ``metrics.json``, the paper's tables, and the figures.

:func:`save_run` writes a recorded episode; :func:`write_report` (``vform report``)
recomputes ``metrics.json`` and the tables from ``run.npz`` alone, and :func:`load_run`
refuses a ``run.npz`` that is not a valid episode (:class:`RunFormatError`, naming the file
and the fault). A folder is assembled under a hidden temporary name and swapped in only
when complete, so a failed run never leaves a folder that looks finished, and only a vform
run folder is ever replaced (:mod:`baselines.safe_output`). ``meta.json`` carries the marker
``"vform_run_folder": 1`` that says so.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from baselines.evaluate import EpisodeRecord, RunFormatError, episode_metrics
from baselines.safe_output import (
    MARKER_KEY,
    MARKER_VERSION,
    check_output_folder,
    clean_stale,
    staging_folder,
    swap_in,
)
from vform_env.metrics import heading_error_deg, position_error
from vform_env.plots import plot_errors, plot_trajectories
from vform_env.render import Renderer, write_video

__all__ = [
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "RunFormatError",
    "load_run",
    "save_run",
    "write_report",
]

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


def _write_tables(folder: Path, record: EpisodeRecord) -> dict:
    metrics = episode_metrics(record)
    metrics["meta"] = record.meta
    roles = role_names(record.layer, record.branch)
    for name, role in zip(record.agents, roles, strict=True):
        metrics["robots"][name]["paper_role"] = role
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    (folder / "table2.md").write_text(table2_markdown(metrics, record.agents, roles))
    (folder / "table3.md").write_text(table3_markdown(metrics))
    return metrics


def _write_figures(folder: Path, record: EpisodeRecord, extra_obstacles=()) -> None:
    plot_trajectories(
        folder / "trajectories.png",
        record.grid,
        record.reference,
        record.poses,
        record.agents,
        record.leader,
        record.robot_radius,
        extra_obstacles,
    )
    plot_errors(
        folder / "position_error.png",
        record.t,
        position_error(record.poses, record.targets),
        record.agents,
        "position error [map units]",
        "Position error of each robot",
    )
    plot_errors(
        folder / "heading_error.png",
        record.t,
        heading_error_deg(record.poses, record.targets),
        record.agents,
        "heading error [deg]",
        "Heading error of each robot",
    )


def _frames(record: EpisodeRecord, every: int) -> Iterator[np.ndarray]:
    # Rendered one at a time as the encoder asks: a long run never sits in memory as video.
    renderer = Renderer(record.grid, record.reference[:, :2], max_pixels=600)
    for k in range(0, len(record.poses), every):
        yield renderer.frame(record.poses[k], record.targets[k], record.robot_radius)


def _write_video(folder: Path, record: EpisodeRecord, every: int = 5) -> Path:
    """``animation.mp4`` when ffmpeg is on the PATH, else ``animation.gif`` (every 5th step,
    20 frames per second: ten times real time), streamed frame by frame."""
    return write_video(_frames(record, every), folder / "animation", fps=20)


def save_run(
    record: EpisodeRecord,
    out: Path,
    extra_obstacles=(),
    video: bool = False,
    overwrite: bool = False,
) -> dict:
    """Writes a complete run folder at ``out`` and returns its metrics.

    ``out`` is checked first (:func:`baselines.safe_output.check_output_folder`): with
    ``overwrite`` only a vform run folder is replaced, by a swap. What killed runs left in
    the same parent is cleaned up first (:func:`baselines.safe_output.clean_stale`).

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is False.
        OutputFolderError: ``out`` may not be written or replaced (the message says why).
    """
    out = check_output_folder(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent)
    staging = staging_folder(out)
    try:
        arrays = record.arrays()
        arrays["extra_obstacles"] = np.asarray(extra_obstacles, dtype=np.int64).reshape(-1, 4)
        np.savez_compressed(staging / "run.npz", **arrays)
        meta = {MARKER_KEY: MARKER_VERSION, **record.meta}
        (staging / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        metrics = _write_tables(staging, record)
        _write_figures(staging, record, extra_obstacles)
        if video:
            _write_video(staging, record)
        staging.chmod(0o755)  # mkdtemp makes it private; a run folder is meant to be shared
        swap_in(staging, out, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return metrics


def _read_meta(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFormatError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise RunFormatError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    meta.pop(MARKER_KEY, None)  # the folder's marker, not a fact about the episode
    return meta


def load_run(folder: Path) -> tuple[EpisodeRecord, np.ndarray]:
    """The record and extra obstacles saved in ``folder/run.npz``.

    Raises:
        FileNotFoundError: No ``run.npz`` in ``folder``.
        RunFormatError: ``run.npz`` (or ``meta.json``) is unreadable, truncated or corrupt,
            misses an array, or holds one of the wrong shape or values; the message names
            the file and the fault.
    """
    folder = Path(folder)
    path = folder / "run.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a run folder")
    meta = _read_meta(folder / "meta.json")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as exc:
        # A damaged archive fails in zipfile, zlib or numpy's header parser with many
        # exception types (BadZipFile, zlib.error, EOFError, ValueError, OSError from a seek
        # to a corrupt offset, NotImplementedError, TokenError, ...): all are this file's fault.
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RunFormatError(f"{path}: not a readable run.npz ({reason})") from None
    try:
        missing = sorted((EpisodeRecord.array_names() | {"extra_obstacles"}) - set(arrays))
        if missing:
            raise RunFormatError(f"missing array(s) {', '.join(map(repr, missing))}")
        record = EpisodeRecord.from_arrays(arrays, meta)
        extra = np.asarray(arrays["extra_obstacles"])
        if extra.ndim != 2 or extra.shape[1] != 4 or extra.dtype.kind not in "iu":
            raise RunFormatError(
                f"extra_obstacles must be integer rows (row0, col0, row1, col1), got dtype "
                f"{extra.dtype} with shape {extra.shape}"
            )
    except RunFormatError as exc:
        raise RunFormatError(f"{path}: {exc}") from None
    return record, extra


def write_report(folder: Path, figures: bool = True) -> dict:
    """Recomputes ``metrics.json``, the tables (and figures) from ``run.npz`` alone."""
    record, extra_obstacles = load_run(folder)
    metrics = _write_tables(Path(folder), record)
    if figures:
        _write_figures(Path(folder), record, [tuple(r) for r in extra_obstacles])
    return metrics
