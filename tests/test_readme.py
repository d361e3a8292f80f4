"""The README's recipes run as written, and its one table is what the saved records give.

Every Python block of the README and of the docs pages runs on its own, from the repository
root, in a fresh interpreter: a reader who copies one block gets what it says, not a
NameError. The README's bash recipe (the paper run) runs as typed, in a scratch folder.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _blocks(language: str) -> list[tuple[str, str]]:
    found = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for match in re.finditer(rf"```{language}\n(.*?)```", text, re.S):
            where = f"{page.relative_to(ROOT)}:{text[: match.start()].count(chr(10)) + 1}"
            found.append((where, match.group(1)))
    return found


PYTHON = _blocks("python")


def test_the_readme_is_a_front_page():
    assert len(README.splitlines()) <= 250
    for part in ("## Install", "pip install -e .", "make demo", "make test", "LICENSE"):
        assert part in README, part
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


@pytest.mark.parametrize(("where", "code"), PYTHON, ids=[where for where, _ in PYTHON])
def test_a_python_block_runs_on_its_own(where, code):
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, f"{where}: {result.stderr[-2000:]}"


def test_the_paper_run_recipe_runs_as_typed(tmp_path):
    recipe = README.split("**1. The paper run**")[1].split("```bash\n")[1].split("```")[0]
    vform = Path(sys.executable).with_name("vform")
    for line in recipe.strip().splitlines():
        argv = shlex.split(line)
        assert argv[0] == "vform", line
        result = subprocess.run(
            [str(vform), *argv[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=600
        )
        assert result.returncode == 0, f"{line}: {result.stderr[-2000:]}"
    assert (tmp_path / "runs" / "paper" / "table2.md").is_file()
    assert (tmp_path / "runs" / "paper" / "run.npz").is_file()


def test_the_headline_table_is_what_the_saved_records_give():
    spec = importlib.util.spec_from_file_location(
        "learning_results", ROOT / "studies" / "learning_results.py"
    )
    results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(results)
    block = README.split(results.HEADLINE_START)[1].split(results.HEADLINE_END)[0]
    assert block.strip() == results.headline().strip(), (
        "the README's table differs from docs/results/data/learning: run "
        "`python studies/learning_results.py page`"
    )
