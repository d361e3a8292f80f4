"""Reading what ``vform train`` recorded beside a model: its ``train.json``.

Standard library only, so that every module that loads a model can ask it (the SB3 adapter
for the action convention, :mod:`baselines.provenance` for the env options).
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["action_convention", "model_file", "training_summary"]


def model_file(path: str | Path) -> Path:
    """The model file ``path`` names: itself, or ``model.zip`` in a training folder."""
    path = Path(path)
    return path / "model.zip" if path.is_dir() else path


def training_summary(model: str | Path) -> tuple[Path | None, dict | None]:
    """``(path, content)`` of the ``train.json`` of the model file ``model``: beside it, or
    one folder up for a checkpoint in ``checkpoints/``; ``(None, None)`` when there is none.

    Raises:
        ValueError: The ``train.json`` is not a JSON object.
    """
    model = Path(model)
    candidates = [model.parent / "train.json"]
    if model.parent.name == "checkpoints":
        candidates.append(model.parent.parent / "train.json")
    for path in candidates:
        if path.is_file():
            try:
                summary = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                raise ValueError(f"{path}: not a readable train.json ({exc})") from None
            if not isinstance(summary, dict):
                raise ValueError(f"{path}: not a train.json (a JSON object expected)")
            return path, summary
    return None, None


def action_convention(model: str | Path) -> str:
    """What the model file ``model``'s actions are (``train.json``'s ``actions``:
    :data:`baselines.sb3.ACTION_CONVENTIONS`); ``"absolute"`` without a record (a model
    written before conventions were recorded, or by another program)."""
    _, summary = training_summary(model_file(model))
    value = (summary or {}).get("actions", "absolute")
    return value if isinstance(value, str) else repr(value)
