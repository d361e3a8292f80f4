import subprocess
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart_runs_and_writes_frames(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "quickstart.py"),
            "--scenario",
            "cluttered",
            "--max-steps",
            "30",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    assert "30 steps" in result.stdout
    with Image.open(tmp_path / "quickstart.gif") as gif:
        assert gif.n_frames == 4 and gif.size[0] > 100
