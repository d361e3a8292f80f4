"""The house rules: which package may import which (docs/architecture.md), checked two ways —
statically over every module's import statements, and by what a fresh interpreter loads."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = (
    "vform_io",
    "vform_model",
    "vform_env",
    "controllers",
    "baselines",
    "vform_eval",
    "vform_cli",
)
# Which of our packages each package may import (its own modules always).
# vform_io (safe output paths, standard library only) is the floor anything may stand on.
ALLOWED = {
    "vform_io": set(),
    "vform_model": {"vform_io"},
    "vform_env": {"vform_io", "vform_model"},
    "controllers": {"vform_io", "vform_model"},
    "baselines": {"vform_io", "vform_model", "vform_env", "controllers"},
    # The evaluation reaches the baselines through one declared door (baselines.kinds).
    "vform_eval": {"vform_io", "vform_model", "vform_env", "controllers", "baselines"},
    "vform_cli": {"vform_io", "vform_model", "vform_env", "controllers", "baselines", "vform_eval"},
}


_OURS = "|".join(OURS)
# "package.module:attribute", the form a string import or an entry point names an object in.
_OBJECT_PATH = re.compile(rf"^({_OURS})(\.\w+)*:\w+")


def _string_target(node: ast.AST) -> str | None:
    """The leading text of a string constant or f-string (``f"vform_cli.{name}"`` ->
    ``vform_cli.``)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0], ast.Constant):
        return str(node.values[0].value)
    return None


def _imports(path: Path) -> set[str]:
    """The top-level packages of ours that ``path`` imports, anywhere in the file: import
    statements, ``import_module`` / ``__import__`` calls, and strings naming one of our
    objects as ``package.module:attribute`` (a string import in waiting)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            text = _string_target(node.args[0])
            if called not in ("import_module", "__import__") or text is None:
                continue
            names = [text]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if not _OBJECT_PATH.match(node.value):
                continue
            names = [node.value.partition(":")[0]]
        else:
            continue
        found.update(n.split(".")[0] for n in names if n.split(".")[0] in OURS)
    return found


def test_the_import_finder_sees_string_imports(tmp_path):
    source = tmp_path / "m.py"
    source.write_text(
        "import importlib\n"
        "def f(name):\n"
        "    importlib.import_module('baselines.sb3')\n"
        "    __import__(f'vform_cli.{name}')\n"
        "RUNNER = 'vform_eval.ray_backend:run_episodes'\n"
        "NOTE = 'controllers: the DMPC'  # prose, not an object path\n"
    )
    assert _imports(source) == {"baselines", "vform_cli", "vform_eval"}


@pytest.mark.parametrize("package", OURS)
def test_imports_point_down_the_layers(package):
    wrong = {
        f"{path.relative_to(ROOT)} imports {other}"
        for path in sorted((ROOT / package).rglob("*.py"))
        for other in _imports(path) - ALLOWED[package] - {package}
    }
    assert not wrong, sorted(wrong)


def _fresh(code: str) -> None:
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr[-2000:]


def test_the_controller_loads_neither_the_simulator_nor_pettingzoo():
    _fresh(
        "import controllers, sys\n"
        "loaded = [m for m in ('pymunk', 'pettingzoo', 'vform_env', 'gymnasium', 'matplotlib')"
        " if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )


def test_the_model_floor_is_numpy_and_numba_only():
    # (numba itself imports scipy and yaml where they are installed: not on the list.)
    _fresh(
        "import vform_model, sys\n"
        "loaded = [m for m in ('pymunk', 'pettingzoo', 'PIL', 'gymnasium', 'vform_env')"
        " if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )


def test_the_env_needs_no_matplotlib_and_no_controller():
    _fresh(
        "import vform_env, sys\n"
        "loaded = [m for m in ('matplotlib', 'controllers', 'baselines', 'vform_eval', 'torch')"
        " if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )


def test_vform_run_with_the_dmpc_loads_no_rl_baseline(tmp_path):
    out = tmp_path / "run"
    _fresh(
        "import sys\n"
        "from vform_cli.main import main\n"
        "argv = ['run', '--scenario', 'paper', '--max-steps', '3', '--quiet',"
        f" '--out', {str(out)!r}]\n"
        "assert main(argv) == 0\n"
        "heavy = ('baselines.sb3', 'baselines.provenance', 'baselines.mappo', 'torch',"
        " 'stable_baselines3', 'ray', 'torchrl')\n"
        "loaded = [m for m in heavy if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    assert (out / "run.npz").is_file()
