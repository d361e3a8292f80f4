"""The sweep folder of ``vform sweep``: what it may hold, and its one file per finished episode.

A *sweep folder* grows while the sweep runs, unlike a run or comparison folder (assembled
hidden and swapped in whole): every finished episode is written at once, atomically
(:func:`vform_io.paths.write_text_atomically`), as ``cells/POLICY__CELLID__seedS.json``,
so an interrupted sweep keeps what it finished and a rerun of the same command runs only
what is missing. The folder holds:

* ``.vform-sweep`` — the marker (``{"vform_sweep": 1}``), written first, before any episode;
* ``cells/*.json`` — one finished episode each (:func:`save_cell`, :func:`load_cells`);
* ``sweep.json``, ``sweep.md``, ``vs_KEY.png``, ``heatmap_METRIC.png`` — rewritten from the
  cell files at the end of every run;
* hidden ``.NAME.partial-PID-TOKEN.EXT`` files of those names: atomic writes in progress
  (or killed: removed once their process is gone, :func:`open_sweep_folder`).

:func:`sweep_refusal` is the rule: vform sweep writes only into a missing folder, an
empty one, or one with the marker holding nothing else; ``--overwrite`` replaces only such
a folder, through :func:`vform_eval.safe_output.swap_in` (the old one renamed aside, an
empty one renamed in, the old one deleted).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

from vform_eval.policies import PolicySpec
from vform_eval.safe_output import (
    check_output_folder,
    clean_stale,
    foreign_reason,
    restore_interrupted,
    staging_folder,
    swap_in,
)
from vform_io.paths import (
    OutputFolderError,
    check_creatable_in,
    check_name_lengths,
    check_path_text,
    check_writable_folder,
    parse_hidden_name,
    process_alive,
    write_text_atomically,
)

__all__ = [
    "CELLS",
    "CELL_FORMAT",
    "MARKER",
    "canonical",
    "cell_file_name",
    "cell_id",
    "cell_label",
    "check_sweep_folder",
    "load_cells",
    "open_sweep_folder",
    "save_cell",
    "sweep_refusal",
    "value_text",
]

MARKER = ".vform-sweep"
"""The marker file every sweep folder holds, written before its first episode."""
CELLS = "cells"
"""The subfolder of the finished episodes."""
CELL_FORMAT = 1
"""``vform_sweep_cell`` in every cell file: its format."""
_MARKER_CONTENT = {"vform_sweep": 1}
_MAX_MARKER_BYTES = 4096
# What vform sweep writes at the top of its folder (besides the marker and cells/).
_OUTPUTS = re.compile(r"^(?:sweep\.json|sweep\.md|vs_[a-z0-9_]+\.png|heatmap_[a-z0-9_]+\.png)$")
# A cell file: policy slug, 16 hex digits of the cell's hash, the seed.
_CELL_FILE = re.compile(r"^[a-z0-9-]+__[0-9a-f]{16}__seed[0-9]+\.json$")
_CELL_KEYS = frozenset({"vform_sweep_cell", "policy", "cell", "cell_id", "seed", "settings", "row"})


def canonical(value) -> str:
    """The canonical JSON text of ``value`` (sorted keys, no spaces, a number as a float,
    so ``0`` and ``0.0`` are one setting): what cell ids hash."""

    def normal(item):
        if isinstance(item, bool) or item is None or isinstance(item, str):
            return item
        if isinstance(item, int | float):
            return float(item)
        if isinstance(item, dict):
            return {str(k): normal(v) for k, v in item.items()}
        if isinstance(item, list | tuple):
            return [normal(v) for v in item]
        return item

    return json.dumps(normal(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def value_text(value) -> str:
    """A grid value as the command line writes it (``0.1``, ``true``, ``null``)."""
    return value if isinstance(value, str) else json.dumps(value)


def cell_label(cell: dict) -> str:
    """``sigma_pos=0.1, noise=true``: a cell as messages and progress bars show it."""
    return ", ".join(f"{key}={value_text(value)}" for key, value in cell.items())


def cell_id(cell: dict) -> str:
    """16 hex digits of the sha256 of the cell's canonical JSON: its name in file names."""
    return hashlib.sha256(canonical(cell).encode()).hexdigest()[:16]


def _policy_slug(policy: str) -> str:
    """A plain spec as it is, ``+`` as ``-`` (``dmpc``, ``dmpc-jacobi``, ``random-shield``:
    each policy its own files); a saved model's spec (a path) as its kind and 8 hex digits of
    the spec's hash (``ppo-1a2b3c4d``)."""
    spec = PolicySpec.parse(policy)
    if spec.path is None:
        return spec.text.replace("+", "-")
    return f"{spec.kind}-{hashlib.sha256(spec.text.encode()).hexdigest()[:8]}"


def cell_file_name(policy: str, cell: dict, seed: int) -> str:
    """``POLICY__CELLID__seedS.json``: the file of one episode."""
    return f"{_policy_slug(policy)}__{cell_id(cell)}__seed{int(seed)}.json"


def _temporary(name: str):
    """The parts of an atomic write's temporary ``.NAME.partial-PID-TOKEN[.EXT]`` (the
    extension is NAME's, none for the marker), or ``None`` for any other name."""
    for candidate in (name, name.rpartition(".")[0]):
        match = parse_hidden_name(candidate) if candidate else None
        if match is not None and match["kind"] == "partial":
            return match
    return None


def _temporary_of(name: str) -> str | None:
    """The file name an atomic write's temporary is for, or ``None``."""
    match = _temporary(name)
    return match["name"] if match is not None else None


def _has_marker(folder: Path) -> bool:
    marker = folder / MARKER
    try:
        if marker.is_symlink() or not marker.is_file():
            return False
        if marker.stat().st_size > _MAX_MARKER_BYTES:
            return False
        content = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(content, dict) and content.get("vform_sweep") == 1


def _plain_file(path: Path) -> bool:
    return not path.is_symlink() and path.is_file()


def _foreign(folder: Path) -> list[str]:
    """What in a marked sweep folder vform sweep did not write."""
    foreign = []
    for entry in folder.iterdir():
        name = entry.name
        if name == CELLS and not entry.is_symlink() and entry.is_dir():
            for cell in entry.iterdir():
                target = _temporary_of(cell.name) or cell.name
                if not (_CELL_FILE.match(target) and _plain_file(cell)):
                    foreign.append(f"{CELLS}/{cell.name}")
            continue
        target = _temporary_of(name) or name
        ours = target == MARKER or _OUTPUTS.match(target) is not None
        if not (ours and _plain_file(entry)):
            foreign.append(name)
    return sorted(foreign)


def sweep_refusal(folder: str | os.PathLike) -> str | None:
    """Why vform sweep may not write into (or replace) the existing folder ``folder``, or
    ``None`` when it may: it is empty, or it holds the marker and nothing but what vform
    sweep writes."""
    folder = Path(folder)
    try:
        if not any(folder.iterdir()):
            return None
        if not _has_marker(folder):
            return f"it is not a vform sweep folder (no {MARKER} marker written by vform sweep)"
        foreign = _foreign(folder)
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    return foreign_reason(foreign)


def check_sweep_folder(out: str | os.PathLike, overwrite: bool = False) -> Path:
    """Checks, before any episode, that vform sweep may write into ``out``; returns the
    absolute path. Nothing is created or removed.

    Raises:
        OutputFolderError: An empty path or an unexpanded ``~``, a name too long, a
            symbolic link, a file, an existing folder that is not empty and not a sweep
            folder vform wrote (or holds other files), a place that cannot be written;
            with ``overwrite``, also a protected folder (``.``, its parents, home, ``/``).

    A sweep folder that an interrupted ``--overwrite`` left in its aside is put back first
    (:func:`vform_eval.safe_output.restore_interrupted`, with a warning).
    """
    shown = str(out)
    check_path_text(out, shown)
    absolute = Path(os.path.abspath(out))
    check_name_lengths(absolute, shown, hidden=overwrite)
    if Path(out).is_symlink() or absolute.is_symlink():
        raise OutputFolderError(f"refusing to write {shown}: it is a symbolic link")
    # A sweep whose --overwrite swap was killed between its renames: its episodes come back.
    restore_interrupted(absolute, sweep_refusal)
    if not os.path.lexists(absolute):
        check_creatable_in(absolute.parent, shown)
        return absolute
    if not absolute.is_dir():
        raise OutputFolderError(f"refusing to write {shown}: it is a file, not a sweep folder")
    reason = sweep_refusal(absolute)
    if reason is not None:
        raise OutputFolderError(f"refusing to write into {shown}: {reason}")
    if overwrite:
        check_output_folder(absolute, True, refusal=sweep_refusal, what="sweep folder")
    else:
        check_writable_folder(absolute)
    return absolute


def _remove_stale_temporaries(folder: Path) -> None:
    """Deletes the temporaries of atomic writes whose process is gone (ours by name, in a
    folder already proven to be a sweep folder)."""
    for parent in (folder, folder / CELLS):
        if not parent.is_dir():
            continue
        for entry in parent.iterdir():
            match = _temporary(entry.name)
            if match is not None and _plain_file(entry) and not process_alive(int(match["pid"])):
                entry.unlink(missing_ok=True)


def open_sweep_folder(out: Path, overwrite: bool = False) -> None:
    """Makes ``out`` (checked by :func:`check_sweep_folder`) ready for episodes: created
    if missing, emptied by a swap with ``overwrite`` (only a sweep folder: the rule is
    checked again), then the marker and ``cells/``."""
    out = Path(out)
    if overwrite and out.is_dir() and any(out.iterdir()):
        clean_stale(out.parent)
        staging = staging_folder(out)
        try:
            staging.chmod(0o755)
            swap_in(staging, out, overwrite=True, refusal=sweep_refusal)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    out.mkdir(parents=True, exist_ok=True)
    reason = sweep_refusal(out)  # again: it may have changed since the check
    if reason is not None:
        raise OutputFolderError(f"refusing to write into {out}: {reason}")
    if not _has_marker(out):
        write_text_atomically(out / MARKER, json.dumps(_MARKER_CONTENT) + "\n")
    (out / CELLS).mkdir(exist_ok=True)
    _remove_stale_temporaries(out)


def save_cell(out: Path, payload: dict) -> Path:
    """Writes one finished episode (its cell file) atomically; never replaces a file."""
    name = cell_file_name(payload["policy"], payload["cell"], payload["seed"])
    text = json.dumps(payload, indent=1, allow_nan=False) + "\n"
    return write_text_atomically(Path(out) / CELLS / name, text, overwrite=False)


def _bad(path: Path, why: str) -> ValueError:
    return ValueError(
        f"{path} is not a vform sweep cell file ({why}); use another --out, or --overwrite "
        "to replace what vform sweep wrote there"
    )


def load_cells(out: Path) -> list[tuple[Path, dict]]:
    """Every finished episode in ``out/cells``, as ``(path, payload)``, sorted by name.

    Raises:
        ValueError: A cell file that cannot be read, is not one vform sweep wrote, or whose
            name does not match its content (naming the file).
    """
    folder = Path(out) / CELLS
    if not folder.is_dir():
        return []
    cells = []
    for path in sorted(folder.iterdir()):
        if _temporary_of(path.name) is not None:
            continue  # an atomic write in progress (or a killed one): not a finished episode
        try:
            payload = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise _bad(path, f"unreadable: {exc}") from None
        except RecursionError:
            raise _bad(path, "nested too deeply") from None
        if not isinstance(payload, dict) or payload.keys() < _CELL_KEYS:
            raise _bad(path, "its keys are not a cell file's")
        if payload["vform_sweep_cell"] != CELL_FORMAT:
            raise _bad(path, f"format {payload['vform_sweep_cell']!r}, not {CELL_FORMAT}")
        try:
            expected = cell_file_name(payload["policy"], payload["cell"], payload["seed"])
        except (TypeError, ValueError, AttributeError) as exc:
            raise _bad(path, str(exc)) from None
        if expected != path.name:
            raise _bad(path, f"its content is that of {expected}")
        row = payload["row"]
        same = {
            "policy": payload["policy"],
            "seed": payload["seed"],
            "cell_id": cell_id(payload["cell"]),
        }
        if (
            payload["cell_id"] != same["cell_id"]
            or not isinstance(row, dict)
            or any(row.get(key) != value for key, value in same.items())
        ):
            raise _bad(path, "its row is not that of its policy, cell and seed")
        cells.append((path, payload))
    return cells
