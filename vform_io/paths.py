"""Writing files without surprises: where vform may write, checked before the work starts.

:func:`check_writable_folder` proves that files can be written in a folder (an ``os.access``
check and a real probe file, since root passes every ``os.access`` check and a read-only
mount or a full disk fails only on the write); :func:`protected_reason` names the folders
no command may replace whole: the filesystem root, the current directory and every folder
above it, the home directory and every folder above it; :func:`check_path_text` refuses
what the shell should have expanded (``~/runs``) and names the filesystem cannot hold.
Standard library only, so every layer of vform may use it.

Hidden work folders. Whatever vform assembles before it is complete lives under a hidden
name in the same folder: ``.NAME.partial-PID-TOKEN`` (TOKEN: 8 lowercase hex digits), made
by :func:`make_hidden_folder`, which first writes the marker file :data:`STAGING_MARKER`
(the PID and the token again) into it; ``.NAME.old-PID-TOKEN`` is what is being replaced,
set aside until the new one is in place. Only a folder whose name has exactly this form,
whose process is gone and (for a partial) whose marker agrees with its name may be removed
by a clean-up (:func:`marked_hidden_folder`): folders of releases before the marker, or of
anyone else, are never touched.

Single files are replaced through a hidden temporary file renamed over them when complete
(:func:`write_file_atomically`), so an interrupted write never leaves half a file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "NAME_MAX_FALLBACK",
    "STAGING_MARKER",
    "OutputFolderError",
    "check_creatable_in",
    "check_name_lengths",
    "check_output_file",
    "check_path_text",
    "check_writable_folder",
    "drop_marker",
    "hidden_name",
    "make_hidden_folder",
    "marked_hidden_folder",
    "parse_hidden_name",
    "process_alive",
    "protected_reason",
    "write_file_atomically",
    "write_text_atomically",
]

_PROBE_BYTES = b"\0" * 4096
NAME_MAX_FALLBACK = 255
"""The longest file name (bytes) assumed where the filesystem does not say."""
STAGING_MARKER = ".vform-staging"
"""The file :func:`make_hidden_folder` writes first into every folder it makes."""
_MARKER_FORMAT = 1
_TOKEN_HEX = 4  # bytes: 8 hex digits
# Exactly what hidden_name writes: a PID and 8 lowercase hex digits, nothing optional.
_HIDDEN = re.compile(
    r"^\.(?P<name>.+)\.(?P<kind>partial|old)-(?P<pid>[1-9][0-9]{0,9})-(?P<token>[0-9a-f]{8})$"
)
_MAX_MARKER_BYTES = 4096
# What link() fails with on a filesystem without hard links (FAT, some network mounts).
_NO_HARD_LINKS = frozenset(
    {errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK}
)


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


def _nearest_existing(path: Path) -> Path:
    ancestor = path
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    return ancestor


def _name_max(folder: Path) -> int:
    """The longest file name (bytes) the filesystem of ``folder`` takes."""
    try:
        found = os.pathconf(_nearest_existing(folder), "PC_NAME_MAX")
    except (OSError, ValueError):
        return NAME_MAX_FALLBACK
    return found if isinstance(found, int) and found > 0 else NAME_MAX_FALLBACK


def hidden_name(name: str, kind: str, token: str, pid: int | None = None) -> str:
    """``.NAME.KIND-PID-TOKEN``: the hidden sibling name of ``name`` (``kind``: ``partial``
    for what is being assembled, ``old`` for what is being replaced)."""
    return f".{name}.{kind}-{os.getpid() if pid is None else pid}-{token}"


def parse_hidden_name(name: str) -> re.Match | None:
    """The parts (``name``, ``kind``, ``pid``, ``token``) of a name :func:`hidden_name`
    wrote, or ``None`` for any other name."""
    return _HIDDEN.match(name)


def check_path_text(path: str | os.PathLike, shown: str | None = None) -> None:
    """Refuses an empty path and one whose first component is ``~`` (or ``~USER`` of an
    existing user): the shell did not expand it (it was quoted), and writing there would
    create a folder literally named ``~``."""
    shown = str(path) if shown is None else shown
    text = os.fspath(path)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if not text:
        raise OutputFolderError("the output path is empty")
    parts = Path(text).parts
    first = parts[0] if parts else ""
    if first == "~" or (first.startswith("~") and os.path.expanduser(first) != first):
        raise OutputFolderError(
            f"refusing to write {shown}: it starts with {first!r}, which the shell did not "
            "expand (it was quoted); write the home folder as $HOME or an absolute path"
        )


def check_name_lengths(path: Path, shown: str, hidden: bool = True, suffix: str = "") -> None:
    """Refuses a path with a component longer than the filesystem takes, and (``hidden``)
    one whose last name is too long for the hidden work name vform makes beside it
    (``.NAME.partial-PID-TOKEN`` and ``suffix``), which would otherwise fail only after the
    work."""
    path = Path(os.path.abspath(path))
    limit = _name_max(path.parent)
    for part in path.parts[1:]:
        if len(os.fsencode(part)) > limit:
            raise OutputFolderError(
                f"refusing to write {shown}: the name {part[:40]}... is "
                f"{len(os.fsencode(part))} bytes, more than the {limit} the filesystem takes"
            )
    if hidden:
        work = hidden_name(path.name, "partial", "0" * 2 * _TOKEN_HEX) + suffix
        if len(os.fsencode(work)) > limit:
            room = limit - (len(os.fsencode(work)) - len(os.fsencode(path.name)))
            raise OutputFolderError(
                f"refusing to write {shown}: its name is {len(os.fsencode(path.name))} bytes; "
                f"vform assembles it as {work[:12]}...{work[-28:]}, which must fit in "
                f"{limit} bytes: give a name of at most {room} bytes"
            )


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
    ancestor = _nearest_existing(parent)
    if not ancestor.is_dir():
        raise OutputFolderError(f"cannot create {shown}: {ancestor} is not a folder")
    _probe(ancestor, shown)


def check_writable_folder(path: str | os.PathLike) -> Path:
    """Checks that files can be written in the folder ``path`` (created if missing).

    Returns the absolute path. Raises :class:`OutputFolderError` for an empty path, one
    starting with an unexpanded ``~``, a name longer than the filesystem takes, a file, a
    path under a file, or a place that cannot be written. Nothing is created.
    """
    shown = str(path)
    check_path_text(path, shown)
    absolute = Path(os.path.abspath(path))
    check_name_lengths(absolute, shown, hidden=False)
    if absolute.is_dir():
        _probe(absolute, shown)
    elif os.path.lexists(absolute):
        raise OutputFolderError(f"{shown} is a file, not a folder")
    else:
        check_creatable_in(absolute.parent, shown)
    return absolute


def make_hidden_folder(parent: Path, name: str, kind: str = "partial") -> Path:
    """A new private folder ``parent/.NAME.KIND-PID-TOKEN`` holding only the marker file
    :data:`STAGING_MARKER` (this PID and TOKEN), written before anything else, so that a
    clean-up can tell it from a folder of anyone else's."""
    parent = Path(parent)
    for _ in range(100):
        token = secrets.token_hex(_TOKEN_HEX)
        folder = parent / hidden_name(name, kind, token)
        try:
            os.mkdir(folder, 0o700)
        except FileExistsError:
            continue
        break
    else:  # pragma: no cover - 100 collisions of 32 random bits
        raise FileExistsError(errno.EEXIST, "no free hidden name", str(parent / name))
    try:
        marker = {"vform_staging": _MARKER_FORMAT, "kind": kind, "pid": os.getpid(), "token": token}
        handle = os.open(folder / STAGING_MARKER, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(json.dumps(marker) + "\n")
    except BaseException:
        _remove_quietly(folder / STAGING_MARKER)
        os.rmdir(folder)
        raise
    return folder


def marked_hidden_folder(folder: Path, kind: str | None = None) -> re.Match | None:
    """The name's parts if ``folder`` is a real folder :func:`make_hidden_folder` made (a
    name of exactly its form, of ``kind`` if given, and a marker file that names the same
    PID and token), else ``None``. Says nothing about whether its process is alive."""
    folder = Path(folder)
    match = parse_hidden_name(folder.name)
    if match is None or (kind is not None and match["kind"] != kind):
        return None
    marker = folder / STAGING_MARKER
    try:
        if (
            folder.is_symlink()
            or not folder.is_dir()
            or marker.is_symlink()
            or not marker.is_file()
        ):
            return None
        if marker.stat().st_size > _MAX_MARKER_BYTES:
            return None
        content = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):  # RecursionError: nested too deeply
        return None
    expected = {
        "vform_staging": _MARKER_FORMAT,
        "kind": match["kind"],
        "pid": int(match["pid"]),
        "token": match["token"],
    }
    return match if content == expected else None


def drop_marker(folder: Path) -> None:
    """Removes the marker from a hidden folder about to become a finished one."""
    _remove_quietly(Path(folder) / STAGING_MARKER)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (in this PID namespace); this process counts."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def _remove_quietly(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


def _sync_folder(folder: Path) -> None:
    """Best effort: makes a rename in ``folder`` durable."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


def write_file_atomically(
    path: str | os.PathLike, write: Callable[[Path], None], overwrite: bool = True
) -> Path:
    """Writes the file ``path`` whole or not at all.

    ``write(temporary)`` writes the content to a new hidden file in the same folder (its
    name ends in ``path``'s suffix, so a writer that goes by the suffix picks the same
    format); it is flushed to disk and renamed over ``path`` only when complete. Any
    failure, Ctrl-C included, removes the temporary file and leaves ``path`` as it was.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is False (checked at the rename
            as well: a file that appeared meanwhile is not replaced).
        OutputFolderError: ``path`` is a symbolic link or not a regular file.
    """
    path = Path(path)
    check_output_file(path, overwrite)
    token = secrets.token_hex(_TOKEN_HEX)
    temporary = path.with_name(hidden_name(path.name, "partial", token) + path.suffix)
    # The mode a plain open() would give (0o666 less the umask), not mkstemp's 0o600.
    handle = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    os.close(handle)
    try:
        write(temporary)
        handle = os.open(temporary, os.O_RDONLY)
        try:
            os.fsync(handle)
        finally:
            os.close(handle)
        check_output_file(path, overwrite)
        if overwrite:
            os.replace(temporary, path)
        else:
            _link_without_clobbering(temporary, path)
    except BaseException:
        _remove_quietly(temporary)
        raise
    _sync_folder(path.parent)
    return path


def check_output_file(path: Path, overwrite: bool) -> None:
    """Refuses to write the file ``path`` if it is a symbolic link, not a regular file, or
    exists and ``overwrite`` is False."""
    if path.is_symlink():
        raise OutputFolderError(f"refusing to write {path}: it is a symbolic link")
    if os.path.lexists(path):
        if not path.is_file():
            raise OutputFolderError(f"refusing to write {path}: it is not a regular file")
        if not overwrite:
            raise FileExistsError(f"{path} already exists (pass --overwrite to replace it)")


def _link_without_clobbering(temporary: Path, path: Path) -> None:
    """Renames ``temporary`` to ``path`` only if ``path`` does not exist (a hard link fails
    if it does; a filesystem without hard links gets a check and a rename)."""
    try:
        os.link(temporary, path)
    except FileExistsError:
        raise FileExistsError(f"{path} already exists (pass --overwrite to replace it)") from None
    except OSError as exc:
        if exc.errno not in _NO_HARD_LINKS:
            raise
        check_output_file(path, overwrite=False)
        os.rename(temporary, path)
        return
    os.unlink(temporary)


def write_text_atomically(path: str | os.PathLike, text: str, overwrite: bool = True) -> Path:
    """:func:`write_file_atomically` for UTF-8 text."""
    return write_file_atomically(
        path, lambda temporary: temporary.write_text(text, encoding="utf-8"), overwrite
    )
