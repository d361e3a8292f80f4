"""The folder a training writes into (``vform train --out DIR``): what in it is vform's, and
how one training replaces another without costing anyone a file.

A training leaves in ``DIR``: ``train.json``, the model (``model.zip`` from SB3, the RLlib
checkpoint folder ``checkpoint/``), ``tb/`` and ``checkpoints/``; ``DIR`` may hold other
files of its owner, which are never touched. The rules, checked before any work by
:func:`check_training_output`:

* ``train.json`` is vform's only if it is a JSON object with the keys every release of
  ``vform train`` wrote (:data:`SUMMARY_KEYS`; ``backend`` absent or ``sb3`` / ``rllib``).
  A ``train.json`` that is not is refused, with or without ``--overwrite``; so is any of the
  five names as a symbolic link, a model with no vform ``train.json`` beside it, and the
  other backend's model.
* A finished training (a vform ``train.json``) is kept unless ``overwrite`` (an error) or
  continued in place with ``resume`` (SB3). With ``overwrite`` the *whole* earlier training
  is replaced — ``train.json``, the model, ``tb/`` and ``checkpoints/``, so that a later
  ``--resume`` cannot pick a checkpoint of the run before — provided every entry in them
  is of a name vform writes (otherwise the one line names the others).
* ``tb/`` or ``checkpoints/`` without a vform ``train.json`` are refused unless ``resume``
  continues there, or they are those of a vform training that stopped before its end (a
  full disk, a crash, Ctrl-C): :data:`UNFINISHED` beside them says so, and ``overwrite``
  then replaces them (every entry of a name vform writes), so that a failed training never
  blocks its own rerun. Nothing is deleted when a training fails: its checkpoints are left
  for ``--resume``.

:class:`TrainingWrite` carries it out. :meth:`~TrainingWrite.start`, once the training is
about to write, moves the earlier training's entries aside into a hidden
``DIR/.train.old-PID-TOKEN`` (marked as vform's); the model is written under a hidden
name and renamed in when complete (:meth:`~TrainingWrite.install_model`,
:meth:`~TrainingWrite.install_checkpoint`), ``train.json`` last, atomically
(:meth:`~TrainingWrite.write_summary`); only then is the aside deleted
(:meth:`~TrainingWrite.finish`). A failure or Ctrl-C before that removes what this training
wrote and puts the earlier one back (:meth:`~TrainingWrite.abort`): an interrupted
``--overwrite`` leaves the previous training as it was (a killed one leaves it in the
aside, where nothing deletes it).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vform_io.paths import (
    STAGING_MARKER,
    OutputFolderError,
    drop_marker,
    make_hidden_folder,
    marked_hidden_folder,
    process_alive,
    write_file_atomically,
    write_text_atomically,
)

__all__ = [
    "CHECKPOINT",
    "CHECKPOINTS",
    "MODEL",
    "OUTPUT_ENTRIES",
    "SUMMARY",
    "SUMMARY_KEYS",
    "TB",
    "UNFINISHED",
    "TrainingOutput",
    "TrainingWrite",
    "check_training_output",
    "read_summary",
]

SUMMARY = "train.json"
MODEL = "model.zip"
CHECKPOINT = "checkpoint"
CHECKPOINTS = "checkpoints"
TB = "tb"
OUTPUT_ENTRIES = (SUMMARY, MODEL, CHECKPOINT, CHECKPOINTS, TB)
"""What a training writes into its folder (SB3: ``model.zip``, RLlib: ``checkpoint/``)."""
UNFINISHED = ".vform-unfinished-training"
"""Written into the folder when a training starts writing, removed when it has finished:
left behind, it vouches that the ``tb/`` and ``checkpoints/`` beside it are vform's."""
_UNFINISHED_TEXT = "vform train: a training that has not finished (yet) wrote here\n"
# The keys every release of `vform train` (SB3 since the first, RLlib since its own) wrote.
SUMMARY_KEYS = frozenset(
    {
        "algo",
        "source",
        "scenario",
        "suite",
        "tasks",
        "timesteps",
        "num_timesteps",
        "resumed_from",
        "resumed_at_timesteps",
        "seed",
        "n_envs",
        "num_agents",
        "max_steps",
        "env_overrides",
        "hyperparameters",
        "wall_time_s",
        "versions",
        "command",
    }
)
_BACKENDS = ("sb3", "rllib", "torchrl")  # torchrl: MAPPO (baselines.mappo), a model.zip
_MAX_SUMMARY_BYTES = 64 * 2**20
_ZIP_MAGIC = b"PK\x03\x04"
_ASIDE = "train"  # DIR/.train.old-PID-TOKEN
# What SB3 and RLlib write under tb/ and checkpoints/ for vform train.
_TB_RUN = re.compile(r"^[a-z0-9]+(?:_\d+)?$")  # SB3: ppo_1, RLlib: ppo
_TB_FILE = re.compile(r"^events\.out\.tfevents\.[^/]+$")
_SB3_CHECKPOINT = re.compile(
    r"^[a-z0-9]+_(?:(?:replay_buffer|vecnormalize)_)?\d+_steps\.(?:zip|pkl|json)$"
)
_RLLIB_CHECKPOINT = re.compile(r"^[a-z0-9]+_\d+_steps$")
_RLLIB_METADATA = "rllib_checkpoint.json"


def read_summary(path: Path) -> tuple[dict | None, str]:
    """``(content, "")`` if ``path`` is a ``train.json`` that ``vform train`` wrote, else
    ``(None, why not)``."""
    try:
        if path.stat().st_size > _MAX_SUMMARY_BYTES:
            return None, "it is far larger than any train.json"
        content = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None, "it is not JSON"
    except RecursionError:
        return None, "it is nested too deeply for a train.json"
    if not isinstance(content, dict):
        return None, "it is not a JSON object"
    missing = sorted(SUMMARY_KEYS - content.keys())
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        return None, f"it lacks the keys vform writes: {', '.join(missing[:3])}{more}"
    if not isinstance(content["algo"], str) or content.get("backend", "sb3") not in _BACKENDS:
        return None, "its algo or backend is not vform's"
    return content, ""


@dataclass(frozen=True)
class TrainingOutput:
    """What :func:`check_training_output` found in a training's folder.

    Attributes:
        out_dir: The folder.
        backend: ``"sb3"`` or ``"rllib"``.
        overwrite, resume: As asked.
        summary: The earlier vform ``train.json``'s content, or ``None``.
        replace: The earlier training's entries that :meth:`TrainingWrite.start` moves
            aside (with ``overwrite``).
        in_place: A resume continues in this folder's earlier output (nothing moved).
    """

    out_dir: Path
    backend: str
    overwrite: bool
    resume: bool
    summary: dict | None = None
    replace: tuple[str, ...] = ()
    in_place: bool = False


def _foreign(out_dir: Path, name: str) -> list[str]:
    """The paths (relative to ``out_dir``) under the entry ``name`` that are not of a kind
    and name ``vform train`` writes there."""
    root = out_dir / name
    if name == SUMMARY:
        return []  # checked by read_summary
    if name == MODEL:
        try:
            with root.open("rb") as handle:
                ours = root.is_file() and handle.read(len(_ZIP_MAGIC)) == _ZIP_MAGIC
        except OSError:
            ours = False
        return [] if ours else [name]
    if name == CHECKPOINT:
        return [] if root.is_dir() and (root / _RLLIB_METADATA).is_file() else [name]
    foreign = []
    if not root.is_dir():
        return [name]
    for entry in sorted(root.iterdir()):
        shown = f"{name}/{entry.name}"
        if entry.is_symlink():
            foreign.append(shown)
        elif name == TB:
            if not (entry.is_dir() and _TB_RUN.match(entry.name)):
                foreign.append(shown)
                continue
            foreign += [
                f"{shown}/{item.name}"
                for item in sorted(entry.iterdir())
                if item.is_symlink() or not item.is_file() or not _TB_FILE.match(item.name)
            ]
        elif entry.is_file() and _SB3_CHECKPOINT.match(entry.name):
            continue
        elif not (
            entry.is_dir()
            and _RLLIB_CHECKPOINT.match(entry.name)
            and (entry / _RLLIB_METADATA).is_file()
        ):
            foreign.append(shown)
    return foreign


def _interrupted_asides(out_dir: Path) -> str:
    """A note naming what an interrupted ``--overwrite`` set aside here, if anything."""
    try:
        found = [
            entry.name
            for entry in sorted(out_dir.iterdir())
            if entry.name.startswith(f".{_ASIDE}.old-")
            and (match := marked_hidden_folder(entry, "old")) is not None
            and not process_alive(int(match["pid"]))
        ]
    except OSError:
        return ""
    if not found:
        return ""
    return f" (the training before an interrupted --overwrite is in {out_dir / found[0]})"


def check_training_output(
    out_dir: str | os.PathLike, backend: str, overwrite: bool = False, resume: bool = False
) -> TrainingOutput:
    """Checks, before any work, what a training into ``out_dir`` may do there (the rules
    in the module's docstring). Nothing is created, moved or removed.

    Raises:
        FileExistsError: A finished vform training is there and neither ``overwrite`` nor
            (SB3) ``resume`` is given.
        OutputFolderError: (a ``ValueError``) anything else that is refused; one line.
    """
    out_dir = Path(out_dir)
    asked = {"backend": backend, "overwrite": bool(overwrite), "resume": bool(resume)}
    if not out_dir.is_dir():
        return TrainingOutput(out_dir, **asked)
    entries = [name for name in OUTPUT_ENTRIES if os.path.lexists(out_dir / name)]
    for name in entries:
        if (out_dir / name).is_symlink():
            raise OutputFolderError(
                f"refusing to write {out_dir}: its {name} is a symbolic link (vform train "
                "writes no links and does not write through one)"
            )
    summary = None
    if SUMMARY in entries:
        summary, why = read_summary(out_dir / SUMMARY)
        if summary is None:
            raise OutputFolderError(
                f"refusing to write {out_dir}: its train.json was not written by vform train "
                f"({why}); move it away or choose another folder"
            )
    product, other = (CHECKPOINT, MODEL) if backend == "rllib" else (MODEL, CHECKPOINT)
    if other in entries:
        kind = "an SB3 model (model.zip)" if other == MODEL else "an RLlib checkpoint (checkpoint/)"
        raise OutputFolderError(f"{out_dir} holds {kind}: give another folder")
    if summary is None:
        if product in entries:
            raise OutputFolderError(
                f"refusing to replace {out_dir / product}: vform train did not write it (no "
                "train.json of vform's beside it)"
            )
        leftovers = [name for name in (TB, CHECKPOINTS) if name in entries]
        if leftovers and not resume:
            if _unfinished(out_dir):
                if overwrite:
                    _refuse_foreign(out_dir, leftovers)
                    return TrainingOutput(out_dir, **asked, replace=tuple(leftovers))
                hint = "continue it with --resume CHECKPOINT, " if backend == "sb3" else ""
                raise OutputFolderError(
                    f"refusing to write {out_dir}: it holds a vform training that did not "
                    f"finish ({'/, '.join(leftovers)}/, no train.json); {hint}replace it with "
                    "--overwrite, or choose another folder"
                )
            hint = "continue it with --resume CHECKPOINT, or " if backend == "sb3" else ""
            raise OutputFolderError(
                f"refusing to write {out_dir}: it holds {'/, '.join(leftovers)}/ but no "
                f"train.json of vform's (an unfinished training? {hint}choose another "
                f"folder){_interrupted_asides(out_dir)}"
            )
        return TrainingOutput(out_dir, **asked, in_place=bool(leftovers))
    if not overwrite:
        if resume:
            return TrainingOutput(out_dir, **asked, summary=summary, in_place=True)
        shown = out_dir / (product if product in entries else SUMMARY)
        flags = "--overwrite or --resume" if backend == "sb3" else "--overwrite"
        raise FileExistsError(f"{shown} already exists (pass {flags})")
    _refuse_foreign(out_dir, entries)
    return TrainingOutput(out_dir, **asked, summary=summary, replace=tuple(entries))


def _refuse_foreign(out_dir: Path, entries: list[str]) -> None:
    """Refuses to replace ``entries`` if any holds a file of a name vform does not write."""
    try:
        foreign = [path for name in entries for path in _foreign(out_dir, name)]
    except OSError as exc:
        raise OutputFolderError(
            f"refusing to replace the training in {out_dir}: it cannot be read "
            f"({exc.strerror or exc})"
        ) from None
    if foreign:
        more = f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
        raise OutputFolderError(
            f"refusing to replace the training in {out_dir}: it holds files vform did not "
            f"write ({', '.join(foreign[:5])}{more})"
        )


def _unfinished(out_dir: Path) -> bool:
    """Whether :data:`UNFINISHED` of vform's is in ``out_dir`` (a regular file, not a link,
    with the text vform writes)."""
    path = out_dir / UNFINISHED
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 1024:
            return False
        return path.read_text(encoding="utf-8", errors="replace") == _UNFINISHED_TEXT
    except OSError:
        return False


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


class TrainingWrite:
    """One training's writes into its folder, as :func:`check_training_output` allowed.

    ``start()`` before the first write, then ``install_model`` / ``install_checkpoint``,
    ``write_summary`` and ``finish()``; ``abort()`` on any failure (a no-op unless an
    earlier training was set aside).
    """

    def __init__(self, output: TrainingOutput):
        self.output = output
        self.out_dir = output.out_dir
        self.aside: Path | None = None

    def start(self) -> None:
        """Creates the folder and marks it :data:`UNFINISHED`; with ``overwrite``, checks it
        again and moves the earlier training's entries aside."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if not os.path.lexists(self.out_dir / UNFINISHED):
            write_text_atomically(self.out_dir / UNFINISHED, _UNFINISHED_TEXT)
        if not self.output.replace:
            return
        output = self.output
        again = check_training_output(self.out_dir, output.backend, True, output.resume)
        if again.replace != output.replace:
            raise OutputFolderError(
                f"refusing to replace the training in {self.out_dir}: it changed while this "
                "one was being set up"
            )
        aside = make_hidden_folder(self.out_dir, _ASIDE, "old")
        moved = []
        try:
            for name in output.replace:
                os.rename(self.out_dir / name, aside / name)
                moved.append(name)
        except BaseException:
            for name in reversed(moved):
                os.rename(aside / name, self.out_dir / name)
            drop_marker(aside)
            os.rmdir(aside)
            raise
        self.aside = aside

    def install_model(self, save: Callable[[Path], object]) -> Path:
        """``save(path)`` writes the SB3 model to a hidden ``.zip`` beside ``model.zip``,
        renamed over it when complete (over an earlier one only when resuming in place)."""
        return write_file_atomically(self.out_dir / MODEL, save, overwrite=self.output.in_place)

    def install_checkpoint(self, save: Callable[[Path], object]) -> Path:
        """``save(folder)`` writes the RLlib checkpoint into a hidden marked folder, renamed
        to ``checkpoint/`` when complete."""
        final = self.out_dir / CHECKPOINT
        staging = make_hidden_folder(self.out_dir, CHECKPOINT, "partial")
        try:
            save(staging)
            drop_marker(staging)
            if os.path.lexists(final):
                raise FileExistsError(f"{final} appeared during the training: not replaced")
            os.rename(staging, final)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return final

    def write_summary(self, summary: dict) -> Path:
        """Writes ``train.json`` atomically (a temporary file renamed over it); resuming in
        place, it replaces the earlier one only if that is still vform's."""
        path = self.out_dir / SUMMARY
        earlier = self.output.in_place and os.path.lexists(path) and not path.is_symlink()
        if earlier and read_summary(path)[0] is None:
            raise OutputFolderError(f"refusing to replace {path}: vform train did not write it")
        # default=repr: an API caller's objects (an action noise) are recorded by their repr.
        text = json.dumps(summary, indent=2, default=repr) + "\n"
        return write_text_atomically(path, text, overwrite=self.output.in_place)

    def finish(self) -> None:
        """Deletes the earlier training and the :data:`UNFINISHED` mark, now that this one
        is complete."""
        if _unfinished(self.out_dir):
            os.unlink(self.out_dir / UNFINISHED)
        if self.aside is not None:
            shutil.rmtree(self.aside, ignore_errors=True)
            self.aside = None

    def abort(self) -> None:
        """After a failure: removes what this training wrote under the earlier one's names
        and puts the earlier one back. Best effort; whatever cannot be put back stays in
        the aside (never deleted)."""
        aside, self.aside = self.aside, None
        if aside is None:
            return  # the UNFINISHED mark stays: it lets --overwrite replace what was written
        for name in OUTPUT_ENTRIES:
            path = self.out_dir / name
            try:
                if os.path.lexists(path) and not path.is_symlink():
                    _remove(path)  # this training's: the earlier entries are in the aside
                if os.path.lexists(aside / name) and not os.path.lexists(path):
                    os.rename(aside / name, path)
            except OSError:
                continue
        try:
            if [entry.name for entry in aside.iterdir()] == [STAGING_MARKER]:
                drop_marker(aside)
                os.rmdir(aside)
            if os.path.lexists(self.out_dir / SUMMARY) and _unfinished(self.out_dir):
                os.unlink(self.out_dir / UNFINISHED)  # the earlier, finished training is back
        except OSError:
            pass  # something could not be put back: it stays there, marked as vform's
