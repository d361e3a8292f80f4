"""Helpers shared by several test modules (on the path through pytest's ``pythonpath``)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["file_tree"]


def file_tree(root: Path) -> dict[str, str]:
    """Every file and link under ``root`` (hidden ones too) -> its sha256 or link target: what
    must come through a refused or failed command byte-identical."""
    out = {}
    for path in sorted(Path(root).rglob("*")):
        key = str(path.relative_to(root))
        if path.is_symlink():
            out[key] = "link:" + os.readlink(path)
        elif path.is_file():
            out[key] = hashlib.sha256(path.read_bytes()).hexdigest()
        else:
            out[key] = "dir"
    return out
