"""Every Python block of the README runs on its own, from the repository root, in a fresh
interpreter: a reader who copies one block gets what it says, not a NameError."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
BLOCKS = [
    (README[: match.start()].count("\n") + 1, match.group(1))
    for match in re.finditer(r"```python\n(.*?)```", README, re.S)
]


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 5


@pytest.mark.parametrize(("line", "code"), BLOCKS, ids=[f"line{line}" for line, _ in BLOCKS])
def test_a_readme_block_runs_on_its_own(line, code):
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, f"README.md:{line}: {result.stderr[-2000:]}"
