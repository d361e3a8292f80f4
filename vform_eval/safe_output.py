"""Output folders that never cost a user a file: checked before the work, replaced by a swap.

This module owns what a *run folder* is and the rules for replacing one; the path-level
checks every layer shares (writability, protected folders) are :mod:`vform_io.paths`'.

A *vform run folder* is one whose ``meta.json`` carries :data:`MARKER_KEY` (written by
:func:`vform_eval.run_folder.save_run` since format 1), or, for folders written before the
marker existed, a ``meta.json`` with the keys every vform version wrote (``scenario``,
``content_hash``, ``seed``) beside a ``run.npz`` that is a zip archive. Either way it may
hold nothing but the files vform writes (:data:`RUN_FOLDER_FILES`): a run folder into which
someone dropped a file of their own is not replaced either.

* :func:`check_output_folder` — call it before the work starts, for a folder that will be
  created or replaced whole: refuses a symbolic link, a file, the current directory or any
  folder above it, the home directory or any folder above it, the filesystem root, an
  existing folder without ``overwrite`` (``FileExistsError``), any existing folder that is
  not a vform run folder, a path starting with an unexpanded ``~``, a name too long for
  its hidden staging name, and a place that cannot be written (``os.access`` and a real
  probe file in the folder that would receive it).
* :func:`check_writable_folder` — the writability part alone, for commands that write files
  *into* a folder rather than replacing it.
* :func:`staging_folder`, :func:`swap_in` — a run is assembled in a hidden sibling
  ``.NAME.partial-PID-TOKEN`` (:func:`vform_io.paths.make_hidden_folder`: its first file is
  the marker :data:`vform_io.paths.STAGING_MARKER`, removed just before it is renamed in)
  and swapped in: the old folder is renamed aside to ``.NAME.old-PID-TOKEN``, the new one
  renamed in, then the old one deleted; a failure in between renames the old one back.
  Both take the rule of what may be replaced (``refusal``), so other kinds of output
  folder (``vform compare``'s) are replaced the same way.
* :func:`restore_interrupted` — called by :func:`check_output_folder` first: a folder that
  a killed replacement left only in its aside (killed between the two renames) is renamed
  back to its name, with a warning that says where it was.
* :func:`clean_stale` — what a killed run left behind in a parent folder, touched only when
  it is provably vform's: the name has exactly the form above, its process is gone, and a
  partial holds the marker that names the same PID and token (it is deleted), or an aside
  is a run folder whose ``meta.json`` carries :data:`MARKER_KEY` and holds nothing else
  (it is renamed back if its original name is free again, the run having been killed
  mid-swap, otherwise deleted). Anything else — folders of releases before the marker,
  anyone's ``.notes.partial-2024`` or ``.thesis.old-backup1`` — is left alone.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path

from vform_io.paths import (
    OutputFolderError,
    check_creatable_in,
    check_name_lengths,
    check_path_text,
    check_writable_folder,
    drop_marker,
    hidden_name,
    make_hidden_folder,
    marked_hidden_folder,
    parse_hidden_name,
    process_alive,
    protected_reason,
)

__all__ = [
    "MARKER_KEY",
    "MARKER_VERSION",
    "RUN_FOLDER_FILES",
    "OutputFolderError",
    "check_output_folder",
    "check_writable_folder",
    "clean_stale",
    "foreign_reason",
    "replace_refusal",
    "report_refusal",
    "restore_interrupted",
    "staging_folder",
    "swap_in",
]

MARKER_KEY = "vform_run_folder"
MARKER_VERSION = 1
# Everything save_run writes; a run folder holding anything else is not replaced.
RUN_FOLDER_FILES = frozenset(
    {
        "run.npz",
        "meta.json",
        "metrics.json",
        "table2.md",
        "table3.md",
        "trajectories.png",
        "position_error.png",
        "heading_error.png",
        "animation.mp4",
        "animation.gif",
    }
)
# The keys record_episode has put in meta.json since the first release: a folder written
# before the marker existed is recognised by them (with a zip archive as run.npz).
_LEGACY_META_KEYS = frozenset({"scenario", "content_hash", "seed"})
_MAX_META_BYTES = 16 * 2**20  # vform writes a few kB; a larger meta.json is not its
_ZIP_MAGIC = b"PK\x03\x04"


def _is_run_folder(folder: Path, legacy: bool = True) -> bool:
    """Whether ``folder``'s ``meta.json`` is vform's: the marker, or (``legacy``) the keys
    of releases before it beside a zip archive as ``run.npz``."""
    meta_path = folder / "meta.json"
    if meta_path.is_symlink() or not meta_path.is_file():
        return False
    try:
        if meta_path.stat().st_size > _MAX_META_BYTES:
            return False
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):  # RecursionError: nested too deeply
        return False
    if not isinstance(meta, dict):
        return False
    if meta.get(MARKER_KEY) == MARKER_VERSION:
        return True
    if not legacy:
        return False
    npz = folder / "run.npz"
    if not meta.keys() >= _LEGACY_META_KEYS or npz.is_symlink() or not npz.is_file():
        return False
    try:
        with npz.open("rb") as handle:
            return handle.read(len(_ZIP_MAGIC)) == _ZIP_MAGIC
    except OSError:
        return False


def _foreign_entries(folder: Path) -> list[str]:
    """Names in ``folder`` that are not plain files vform writes into a run folder."""
    return sorted(
        entry.name
        for entry in folder.iterdir()
        if entry.name not in RUN_FOLDER_FILES or entry.is_symlink() or not entry.is_file()
    )


def replace_refusal(folder: str | os.PathLike) -> str | None:
    """Why the existing folder ``folder`` must not be replaced, or ``None`` when it may."""
    folder = Path(folder)
    try:
        if not _is_run_folder(folder):
            return "it is not a vform run folder (no meta.json written by vform)"
        foreign = _foreign_entries(folder)
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    return foreign_reason(foreign)


def report_refusal(folder: str | os.PathLike) -> str | None:
    """Why ``vform report`` may not write its files into the existing folder ``folder``, or
    ``None``: only a folder whose ``meta.json`` carries :data:`MARKER_KEY` is vform's own
    (a copy of a ``run.npz`` beside someone's ``table2.md`` is not), and never through a
    link."""
    folder = Path(folder)
    if folder.is_symlink():
        return "it is a symbolic link"
    try:
        if not _is_run_folder(folder, legacy=False):
            return (
                f"its meta.json does not carry vform's run-folder marker ({MARKER_KEY}): the "
                "files there may be someone else's"
            )
        links = sorted(
            name
            for name in RUN_FOLDER_FILES
            if os.path.lexists(folder / name)
            and ((folder / name).is_symlink() or not (folder / name).is_file())
        )
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    if links:
        one = len(links) == 1
        return (
            f"its {', '.join(links[:3])} {'is a' if one else 'are'} symbolic "
            f"link{'' if one else 's'} or not {'a regular file' if one else 'regular files'}"
        )
    return None


def foreign_reason(foreign: list[str]) -> str | None:
    """``"it holds files vform did not write (a, b and 3 more)"``, or ``None`` for none."""
    if not foreign:
        return None
    more = f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
    return f"it holds files vform did not write ({', '.join(foreign[:5])}{more})"


def check_output_folder(
    path: str | os.PathLike,
    overwrite: bool = False,
    *,
    refusal: Callable[[Path], str | None] = replace_refusal,
    what: str = "run folder",
) -> Path:
    """Checks, before any work, that a folder may be created or replaced whole at ``path``.

    Returns the absolute path. Nothing is created or removed; a folder that an interrupted
    replacement left in its aside is put back first (:func:`restore_interrupted`, with a
    warning). ``refusal`` says why an existing folder may not be replaced (default:
    :func:`replace_refusal`, the run-folder rule); ``what`` names the kind of folder in the
    messages.

    Raises:
        FileExistsError: ``path`` is an existing folder and ``overwrite`` is False.
        OutputFolderError: ``path`` is empty, starts with an unexpanded ``~``, has a name
            too long for its hidden staging name, is a symbolic link, a file, the current
            directory or a folder above it, the home directory or a folder above it, the
            filesystem root, an existing folder ``refusal`` refuses (with ``overwrite``), or
            its parent cannot be created or written.
    """
    shown = str(path)
    check_path_text(path, shown)
    absolute = Path(os.path.abspath(path))
    check_name_lengths(absolute, shown)
    if Path(path).is_symlink() or absolute.is_symlink():
        raise OutputFolderError(f"refusing to write {shown}: it is a symbolic link")
    restore_interrupted(absolute, refusal)
    reason = protected_reason(Path(os.path.realpath(absolute)))
    if reason is not None:
        raise OutputFolderError(f"refusing to write {shown}: {reason}")
    if os.path.lexists(absolute):
        if not absolute.is_dir():
            raise OutputFolderError(f"refusing to write {shown}: it is a file, not a {what}")
        if not overwrite:
            raise FileExistsError(f"{shown} already exists (pass --overwrite to replace it)")
        reason = refusal(absolute)
        if reason is not None:
            raise OutputFolderError(f"refusing to replace {shown}: {reason}")
    check_creatable_in(absolute.parent, shown)
    return absolute


def staging_folder(out: Path) -> Path:
    """A fresh hidden sibling ``.NAME.partial-PID-TOKEN`` of ``out`` to assemble it in,
    holding only vform's marker file (which :func:`swap_in` removes)."""
    return make_hidden_folder(Path(out).parent, Path(out).name, "partial")


def swap_in(
    staging: Path,
    out: Path,
    overwrite: bool = False,
    refusal: Callable[[Path], str | None] = replace_refusal,
) -> None:
    """Moves the complete ``staging`` folder to ``out``, replacing a folder there that
    ``refusal`` allows (default: a vform run folder).

    The existing folder is checked again (it may have changed while the episode ran),
    renamed aside, the new one renamed in, and only then the old one deleted; if the second
    rename fails the old folder is renamed back.
    """
    staging, out = Path(staging), Path(out)
    if os.path.lexists(out):
        if not overwrite:
            raise FileExistsError(f"{out} already exists (pass --overwrite to replace it)")
        reason = refusal(out) if not out.is_symlink() else "it is a symbolic link"
        if reason is not None:
            raise OutputFolderError(f"refusing to replace {out}: {reason}")
        aside = out.parent / hidden_name(out.name, "old", secrets.token_hex(4))
        # Killed from here on: the old folder is in the aside, which the next run puts
        # back (restore_interrupted) or, once the new one is in place, deletes (clean_stale).
        os.rename(out, aside)
        try:
            # Unmarked only now, so that a staging folder killed before is still cleaned up.
            drop_marker(staging)
            os.rename(staging, out)
        except BaseException:
            os.rename(aside, out)
            raise
        # A failure here leaves only the aside, which the next save to this parent removes.
        shutil.rmtree(aside, ignore_errors=True)
    else:
        drop_marker(staging)
        os.rename(staging, out)


def restore_interrupted(
    out: str | os.PathLike, refusal: Callable[[Path], str | None] = replace_refusal
) -> Path | None:
    """Puts back the folder ``out`` where a replacement killed between its two renames left
    it: ``out`` is missing and a sibling ``.NAME.old-PID-TOKEN`` of a process that is gone
    is a real folder that ``refusal`` accepts (vform's, holding only vform's files). It is
    renamed back (the newest, if there are several) and a warning says where it was; returns
    the aside it came from, or ``None`` when there was nothing to restore."""
    out = Path(out)
    if os.path.lexists(out):
        return None
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return None
    found = []
    for entry in entries:
        match = parse_hidden_name(entry.name)
        if match is None or match["kind"] != "old" or match["name"] != out.name:
            continue
        try:
            if entry.is_symlink() or not entry.is_dir() or process_alive(int(match["pid"])):
                continue
            if refusal(entry) is None:
                found.append((entry.stat().st_mtime, entry))
        except OSError:
            continue
    if not found:
        return None
    aside = max(found)[1]
    try:
        os.rename(aside, out)
    except OSError as exc:
        warnings.warn(
            f"{aside} holds the folder {out} an interrupted run set aside; it could not be "
            f"put back ({exc.strerror or exc}): move it there yourself",
            stacklevel=2,
        )
        return None
    warnings.warn(
        f"{out} was put back from {aside}, where an interrupted run had set it aside",
        stacklevel=2,
    )
    return aside


def clean_stale(parent: str | os.PathLike) -> list[Path]:
    """Removes (or restores) what killed runs left in ``parent``; returns what it touched.

    Only what is provably vform's, and only when the process named in it is gone: a
    ``.NAME.partial-PID-TOKEN`` folder that holds the marker naming that PID and token
    (deleted), and a ``.NAME.old-PID-TOKEN`` folder that is a run folder with
    :data:`MARKER_KEY` in its ``meta.json`` and nothing else in it (renamed back to NAME
    when that is free, else deleted). A partial without the marker (written by a release
    before it, or not by vform) and any other folder are left alone: a stale folder costs
    disk space, a wrong guess would cost someone's files. A run in another PID namespace
    (another container writing to the same folder) is not seen, so do not share one output
    parent between containers. Best effort: a folder that cannot be read or removed is
    skipped.
    """
    parent = Path(parent)
    touched = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return touched
    for entry in entries:
        match = parse_hidden_name(entry.name)
        if match is None or entry.is_symlink() or not entry.is_dir():
            continue
        if process_alive(int(match["pid"])):
            continue
        try:
            if match["kind"] == "partial":
                if marked_hidden_folder(entry, "partial") is None:
                    continue
            else:
                if not _is_run_folder(entry, legacy=False) or _foreign_entries(entry):
                    continue
                original = parent / match["name"]
                if not os.path.lexists(original):
                    # Killed between the two renames of a swap: the old run is all there is.
                    os.rename(entry, original)
                    touched.append(original)
                    continue
        except OSError:
            continue
        shutil.rmtree(entry, ignore_errors=True)
        touched.append(entry)
    return touched
