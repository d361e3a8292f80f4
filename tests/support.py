"""Helpers shared by several test modules (on the path through pytest's ``pythonpath``)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["Payload", "file_tree", "one_line"]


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


def one_line(capsys, status: int, expected: str) -> str:
    """The command's exit status was 2 and stderr one line holding ``expected``, with no
    traceback; returns that line."""
    assert status == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err and expected in lines[0], lines[0]
    return lines[0]


class Payload:
    """Pickled, it creates ``marker`` when unpickled (what any code in a pickle could do):
    the crafted files of the no-code-from-data tests carry one."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))
