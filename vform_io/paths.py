"""Writing files without surprises: where vform may write, checked before the work starts.

:func:`check_writable_folder` proves that files can be written in a folder (an ``os.access``
check and a real probe file, since root passes every ``os.access`` check and a read-only
mount or a full disk fails only on the write); :func:`protected_reason` names the folders
no command may replace whole: the filesystem root, the current directory and every folder
above it, the home directory and every folder above it. Standard library only, so every
layer of vform may use it.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["OutputFolderError", "check_creatable_in", "check_writable_folder", "protected_reason"]

_PROBE_BYTES = b"\0" * 4096


class OutputFolderError(ValueError):
    """An output path that vform refuses to write or replace (one line: path and reason)."""


def protected_reason(real: Path) -> str | None:
    """Why the resolved folder ``real`` may never be replaced, or ``None``."""
    if real == Path(real.anchor):
        return "it is the filesystem root"
    cwd = Path(os.path.realpath(os.getcwd()))
    if real == cwd:
        return "it is the current directory"
    if real in cwd.parents:
        return "it is a parent of the current directory"
    try:
        home = Path(os.path.realpath(Path.home()))
    except (RuntimeError, KeyError):  # no HOME and no passwd entry: nothing to protect
        return None
    if real == home:
        return "it is the home directory"
    if real in home.parents:
        return "it is a parent of the home directory"
    return None


def _probe(folder: Path, shown: str) -> None:
    """A real write in ``folder``: ``os.access`` is not the whole story (read-only mounts,
    full disks, ACLs, and root passes every ``os.access`` check)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputFolderError(f"cannot write {shown}: {folder} is not writable")
    try:
        handle, name = tempfile.mkstemp(prefix=".vform-write-probe-", dir=folder)
        try:
            os.write(handle, _PROBE_BYTES)
        finally:
            os.close(handle)
            os.unlink(name)
    except OSError as exc:
        raise OutputFolderError(f"cannot write {shown}: {folder}: {exc.strerror or exc}") from None


def check_creatable_in(parent: Path, shown: str) -> None:
    """Checks that the folders missing down to ``parent`` could be created: the nearest
    existing folder above is where they would be, and it must be writable."""
    ancestor = parent
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputFolderError(f"cannot create {shown}: {ancestor} is not a folder")
    _probe(ancestor, shown)


def check_writable_folder(path: str | os.PathLike) -> Path:
    """Checks that files can be written in the folder ``path`` (created if missing).

    Returns the absolute path. Raises :class:`OutputFolderError` for a file, a path under a
    file, or a place that cannot be written. Nothing is created.
    """
    shown = str(path)
    absolute = Path(os.path.abspath(path))
    if absolute.is_dir():
        _probe(absolute, shown)
    elif os.path.lexists(absolute):
        raise OutputFolderError(f"{shown} is a file, not a folder")
    else:
        check_creatable_in(absolute.parent, shown)
    return absolute
