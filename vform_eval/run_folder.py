"""A run folder: ``run.npz``, ``metrics.json``, the paper's tables, and the figures.

:func:`save_run` writes a recorded episode; :func:`write_report` (``vform report``)
recomputes ``metrics.json`` and the tables from ``run.npz`` alone, and :func:`load_run`
refuses a ``run.npz`` that is not a valid episode (:class:`RunFormatError`, naming the file
and the fault). A folder is assembled under a hidden temporary name and swapped in only
when complete, so a failed run never leaves a folder that looks finished, and only a vform
run folder is ever replaced (:mod:`vform_eval.safe_output`). ``meta.json`` carries the marker
``"vform_run_folder": 1`` that says so.

``vform report`` writes into the run folder itself only when it carries the marker
(:func:`vform_eval.safe_output.report_refusal`: a ``run.npz`` copied beside someone's own
``table2.md`` is not overwritten), each file as a hidden temporary renamed over its name
when complete (a full disk leaves no half ``trajectories.png``; a symbolic link is
refused); anywhere else it writes a new run folder (``out``).

Reading is bounded: ``run.npz`` must be a regular file (not a FIFO or a device) of at most
:data:`MAX_RUN_BYTES` unpacked, every member's CRC is checked before its arrays are used,
and ``meta.json`` is at most :data:`MAX_META_BYTES` of plain JSON (no NaN or Infinity,
nesting within Python's limit).
"""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np

from vform_eval.metrics import heading_error_deg, position_error
from vform_eval.plots import plot_errors, plot_trajectories
from vform_eval.record import EpisodeRecord, RunFormatError
from vform_eval.safe_output import (
    MARKER_KEY,
    MARKER_VERSION,
    OutputFolderError,
    check_output_folder,
    clean_stale,
    report_refusal,
    staging_folder,
    swap_in,
)
from vform_eval.tables import role_names, table2_markdown, table3_markdown
from vform_eval.video import write_run_video
from vform_io.paths import write_file_atomically, write_text_atomically

__all__ = [
    "MAX_META_BYTES",
    "MAX_RUN_BYTES",
    "RunFormatError",
    "load_run",
    "save_run",
    "write_report",
]

MAX_RUN_BYTES = 8 * 2**30
"""The most a ``run.npz`` may unpack to (a 10^8-cell map is 100 MB of it)."""
MAX_META_BYTES = 16 * 2**20
"""The largest ``meta.json`` read (vform writes a few kB)."""


def _write_tables(folder: Path, record: EpisodeRecord, source: Path | None = None) -> dict:
    metrics = record.metrics()
    metrics["meta"] = record.meta
    roles = role_names(record.layer, record.branch)
    for name, role in zip(record.agents, roles, strict=True):
        metrics["robots"][name]["paper_role"] = role
    try:
        text = json.dumps(metrics, indent=2, allow_nan=False) + "\n"
    except ValueError:
        # Every saved number is checked finite and bounded; what is left is an overflow.
        raise RunFormatError(
            f"{source or 'the record'}: its numbers do not score to finite metrics"
        ) from None
    write_text_atomically(folder / "metrics.json", text)
    write_text_atomically(folder / "table2.md", table2_markdown(metrics, record.agents, roles))
    write_text_atomically(folder / "table3.md", table3_markdown(metrics))
    return metrics


def _figure(path: Path, draw, *args, **kwargs) -> None:
    """``draw(path, ...)`` through a hidden temporary renamed over ``path``."""
    write_file_atomically(path, lambda temporary: draw(temporary, *args, **kwargs))


def _write_figures(folder: Path, record: EpisodeRecord) -> None:
    _figure(
        folder / "trajectories.png",
        plot_trajectories,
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
    _figure(
        folder / "position_error.png",
        plot_errors,
        record.t,
        position_error(record.poses, record.targets),
        record.agents,
        "position error [map units]",
        "Position error of each robot",
        failed_at=record.failed_at,
    )
    _figure(
        folder / "heading_error.png",
        plot_errors,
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
    figures: bool = True,
) -> dict:
    """Writes a complete run folder at ``out`` and returns its metrics (``figures``: with
    the three figures).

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
        if figures:
            _write_figures(staging, record)
        if video:
            write_run_video(staging / "animation", record)
        staging.chmod(0o755)  # mkdtemp makes it private; a run folder is meant to be shared
        swap_in(staging, out, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return metrics


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def _read_meta(path: Path) -> dict:
    if not path.is_file():
        if path.exists() or path.is_symlink():
            raise RunFormatError(f"{path}: not a regular file")
        return {}
    try:
        size = path.stat().st_size
        if size > MAX_META_BYTES:
            raise RunFormatError(f"{path}: {size:,} bytes, far more than any meta.json")
        # NaN and Infinity are not JSON: metrics.json could not repeat them.
        meta = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFormatError(f"{path}: not valid JSON ({exc})") from None
    except ValueError as exc:
        raise RunFormatError(f"{path}: {exc}") from None
    except RecursionError:
        raise RunFormatError(f"{path}: nested too deeply for a meta.json") from None
    if not isinstance(meta, dict):
        raise RunFormatError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    meta.pop(MARKER_KEY, None)  # the folder's marker, not a fact about the episode
    return meta


def _check_archive(path: Path) -> None:
    """Refuses a ``run.npz`` that unpacks to more than :data:`MAX_RUN_BYTES` or whose
    members fail their CRC (a flipped byte numpy's reader would not notice)."""
    with zipfile.ZipFile(path) as archive:
        unpacked = sum(info.file_size for info in archive.infolist())
        if unpacked > MAX_RUN_BYTES:
            raise RunFormatError(
                f"{path}: unpacks to {unpacked:,} bytes, more than MAX_RUN_BYTES "
                f"({MAX_RUN_BYTES:,})"
            )
        damaged = archive.testzip()
    if damaged is not None:
        raise RunFormatError(
            f"{path}: not a readable run.npz ({damaged} is damaged: its CRC does not match)"
        )


def _run_file(folder: Path) -> Path:
    """``folder/run.npz``, a regular file."""
    path = folder / "run.npz"
    if not path.is_file():
        if path.exists():
            raise RunFormatError(f"{path}: not a regular file, so not a run.npz")
        raise FileNotFoundError(f"{path} not found: not a run folder")
    return path


def load_run(folder: Path) -> EpisodeRecord:
    """The record saved in ``folder/run.npz`` (and its labels in ``meta.json``).

    Raises:
        FileNotFoundError: No ``run.npz`` in ``folder``.
        RunFormatError: ``run.npz`` (or ``meta.json``) is not a regular file, unreadable,
            truncated or corrupt (a CRC that does not match), too large, misses an array, or
            holds one of the wrong shape or values; ``meta.json`` is not plain JSON. The
            message names the file and the fault.
    """
    path = _run_file(Path(folder))
    meta = _read_meta(path.parent / "meta.json")
    try:
        _check_archive(path)
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except RunFormatError:
        raise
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


def write_report(
    folder: Path, figures: bool = True, out: Path | None = None, overwrite: bool = False
) -> dict:
    """Recomputes ``metrics.json``, the tables (and figures) from ``run.npz`` alone.

    Without ``out`` they are written into ``folder``, which must be a vform run folder
    (:func:`vform_eval.safe_output.report_refusal`), each file atomically; with ``out``, a
    new run folder is written there (:func:`save_run`: ``out`` checked before anything is
    read, replaced only with ``overwrite`` and only if it is a vform run folder).

    Raises:
        FileNotFoundError: No ``run.npz`` in ``folder``.
        RunFormatError: ``run.npz`` or ``meta.json`` is not a valid episode.
        OutputFolderError: ``folder`` (without ``out``) or ``out`` may not be written.
    """
    folder = Path(folder)
    if out is not None:
        check_output_folder(out, overwrite)
        return save_run(load_run(folder), Path(out), overwrite=overwrite, figures=figures)
    _run_file(folder)
    reason = report_refusal(folder)
    if reason is not None:
        raise OutputFolderError(
            f"refusing to write the report into {folder}: {reason}; give --out NEW_FOLDER "
            "to write it there"
        )
    record = load_run(folder)
    metrics = _write_tables(folder, record, folder / "run.npz")
    if figures:
        _write_figures(folder, record)
    return metrics
