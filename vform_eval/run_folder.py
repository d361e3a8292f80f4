"""A run folder: ``run.npz``, ``metrics.json``, the paper's tables, and the figures.

:func:`save_run` writes a recorded episode; :func:`write_report` (``vform report``)
recomputes ``metrics.json`` and the tables from ``run.npz`` alone, and :func:`load_run`
refuses a ``run.npz`` that is not a valid episode (:class:`RunFormatError`, naming the file
and the fault). A folder is assembled under a hidden temporary name and swapped in only
when complete, so a failed run never leaves a folder that looks finished, and only a vform
run folder is ever replaced (:mod:`vform_eval.safe_output`). ``meta.json`` carries the marker
``"vform_run_folder": 1`` that says so.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from vform_eval.metrics import heading_error_deg, position_error
from vform_eval.plots import plot_errors, plot_trajectories
from vform_eval.record import EpisodeRecord, RunFormatError
from vform_eval.safe_output import (
    MARKER_KEY,
    MARKER_VERSION,
    check_output_folder,
    clean_stale,
    staging_folder,
    swap_in,
)
from vform_eval.tables import role_names, table2_markdown, table3_markdown
from vform_eval.video import write_run_video

__all__ = ["RunFormatError", "load_run", "save_run", "write_report"]


def _write_tables(folder: Path, record: EpisodeRecord) -> dict:
    metrics = record.metrics()
    metrics["meta"] = record.meta
    roles = role_names(record.layer, record.branch)
    for name, role in zip(record.agents, roles, strict=True):
        metrics["robots"][name]["paper_role"] = role
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    (folder / "table2.md").write_text(table2_markdown(metrics, record.agents, roles))
    (folder / "table3.md").write_text(table3_markdown(metrics))
    return metrics


def _write_figures(folder: Path, record: EpisodeRecord) -> None:
    plot_trajectories(
        folder / "trajectories.png",
        record.grid,
        record.reference,
        record.poses,
        record.agents,
        record.leader,
        record.robot_radius,
        record.extra_obstacles,
        moving=record.moving_obstacles,
        moving_radius=record.moving_obstacle_radius,
        failed_at=record.failed_at,
        leaders=record.leaders(),
    )
    plot_errors(
        folder / "position_error.png",
        record.t,
        position_error(record.poses, record.targets),
        record.agents,
        "position error [map units]",
        "Position error of each robot",
        failed_at=record.failed_at,
    )
    plot_errors(
        folder / "heading_error.png",
        record.t,
        heading_error_deg(record.poses, record.targets),
        record.agents,
        "heading error [deg]",
        "Heading error of each robot",
        failed_at=record.failed_at,
    )


def save_run(
    record: EpisodeRecord,
    out: Path,
    video: bool = False,
    overwrite: bool = False,
) -> dict:
    """Writes a complete run folder at ``out`` and returns its metrics.

    ``out`` is checked first (:func:`vform_eval.safe_output.check_output_folder`): with
    ``overwrite`` only a vform run folder is replaced, by a swap. What killed runs left in
    the same parent is cleaned up first (:func:`vform_eval.safe_output.clean_stale`).

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is False.
        OutputFolderError: ``out`` may not be written or replaced (the message says why).
    """
    out = check_output_folder(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent)
    staging = staging_folder(out)
    try:
        np.savez_compressed(staging / "run.npz", **record.arrays())
        meta = {MARKER_KEY: MARKER_VERSION, **record.meta}
        (staging / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        metrics = _write_tables(staging, record)
        _write_figures(staging, record)
        if video:
            write_run_video(staging / "animation", record)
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


def load_run(folder: Path) -> EpisodeRecord:
    """The record saved in ``folder/run.npz`` (and its labels in ``meta.json``).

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
        return EpisodeRecord.from_arrays(arrays, meta)
    except RunFormatError as exc:
        raise RunFormatError(f"{path}: {exc}") from None


def write_report(folder: Path, figures: bool = True) -> dict:
    """Recomputes ``metrics.json``, the tables (and figures) from ``run.npz`` alone."""
    record = load_run(folder)
    metrics = _write_tables(Path(folder), record)
    if figures:
        _write_figures(Path(folder), record)
    return metrics
