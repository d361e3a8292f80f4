"""The RL examples run end to end at smoke size."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> str:
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_train_ppo_example(tmp_path):
    out = _run("train_ppo.py", "--timesteps", "300", "--max-steps", "30", "--eval-steps", "20",
               "--out", str(tmp_path))  # fmt: skip
    assert "trained" in out and (tmp_path / "model.zip").is_file()
    metrics = json.loads(out.strip().splitlines()[-1])
    assert metrics["steps"] == 20 and metrics["mean_pos_error"] >= 0


def test_compare_policies_example(tmp_path):
    out = _run("compare_policies.py", "--max-steps", "15", "--out", str(tmp_path))
    lines = out.splitlines()
    assert [line.split()[0] for line in lines[1:4]] == ["dmpc", "pf", "random"]
    assert (tmp_path / "comparison.md").is_file() and (tmp_path / "comparison.json").is_file()
