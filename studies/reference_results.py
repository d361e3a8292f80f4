"""The reference results: the cheap rows every change of behaviour must keep or show, saved,
paged and rerun.

They are the smoke suite's ``dmpc``, ``pf`` and ``random`` (``vform compare --suite smoke``)
and the paper run (``vform run --scenario paper``): its metrics and its closed loop, the
poses of every robot every :data:`EVERY` steps. ``tests/test_reference_results.py`` reruns
them and fails when the saved files (and so the docs page made from them) disagree with
the code. A change of behaviour therefore shows up in the commit that changes it, and that
commit must also update the files (``collect``) and the page (``page``).

    python studies/reference_results.py collect   # rerun; write docs/results/data/reference/
    python studies/reference_results.py page      # docs/results/reference.md from those files
    python studies/reference_results.py check     # rerun and list what differs (the test)

The comparison leaves out wall-clock numbers (solve and step times), which no rerun
repeats. Counts, flags and steps must be equal. Other numbers must agree to a relative
1e-6, and positions to 1e-6 map units: the loop is deterministic, and the tolerance only
absorbs the last-digit differences between CPUs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from vform_cli.main import main as vform
from vform_eval.compare import compare

ROOT = Path(__file__).resolve().parent.parent
# The commit / date / machine stamp of the learning results, from the sibling script.
_SPEC = importlib.util.spec_from_file_location(
    "learning_results", ROOT / "studies/learning_results.py"
)
_LEARNING = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(_LEARNING)
stamp = _LEARNING.stamp
DATA = ROOT / "docs" / "results" / "data" / "reference"
PAGE = ROOT / "docs" / "results" / "reference.md"
SMOKE = ("dmpc", "pf", "random")
EVERY = 25  # [steps] between the saved poses of the paper run
COMPARE = "vform compare --suite smoke --policy dmpc,pf,random"
RUN = "vform run --scenario paper --out RUN"


def _timing(key: str) -> bool:
    return key.endswith("_s") and ("time" in key or "solve" in key) and key != "time_to_goal_s"


def _untimed(value):
    """``value`` without its wall-clock entries (solve and step times)."""
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if not _timing(k) and k != "solver"}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def smoke_rows() -> list[dict]:
    return _untimed(compare("smoke", list(SMOKE), episodes=1)["rows"])


def paper_run() -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "run"
        if vform(["run", "--scenario", "paper", "--quiet", "--out", str(out)]) != 0:
            raise RuntimeError("vform run --scenario paper failed")
        metrics = json.loads((out / "metrics.json").read_text())
        with np.load(out / "run.npz") as data:
            poses = data["poses"][::EVERY]
    metrics.pop("meta", None)
    return {"metrics": _untimed(metrics), "every": EVERY, "poses": poses.round(9).tolist()}


def collect() -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    where = stamp()
    smoke = {"command": COMPARE, "stamp": where, "rows": smoke_rows()}
    paper = {"command": RUN, "stamp": where, **paper_run()}
    (DATA / "smoke.json").write_text(json.dumps(smoke, indent=1) + "\n")
    (DATA / "paper_run.json").write_text(json.dumps(paper) + "\n")


def _differences(saved, fresh, where: str) -> list[str]:
    if isinstance(saved, dict) and isinstance(fresh, dict):
        if saved.keys() != fresh.keys():
            return [f"{where}: keys {sorted(saved)} saved, {sorted(fresh)} now"]
        out = []
        for key in saved:
            out += _differences(saved[key], fresh[key], f"{where}.{key}")
        return out
    if isinstance(saved, list) and isinstance(fresh, list):
        if len(saved) != len(fresh):
            return [f"{where}: {len(saved)} items saved, {len(fresh)} now"]
        out = []
        for k, (a, b) in enumerate(zip(saved, fresh, strict=True)):
            out += _differences(a, b, f"{where}[{k}]")
        return out
    exact = isinstance(saved, bool | int | str) or saved is None
    if exact and not isinstance(saved, float):
        return [] if saved == fresh else [f"{where}: {saved!r} saved, {fresh!r} now"]
    if isinstance(fresh, int | float) and math.isclose(saved, fresh, rel_tol=1e-6, abs_tol=1e-9):
        return []
    return [f"{where}: {saved!r} saved, {fresh!r} now"]


def check() -> list[str]:
    """What differs between the saved reference results and a rerun (empty: nothing)."""
    smoke = json.loads((DATA / "smoke.json").read_text())
    paper = json.loads((DATA / "paper_run.json").read_text())
    out = _differences(smoke["rows"], smoke_rows(), "smoke")
    fresh = paper_run()
    out += _differences(paper["metrics"], fresh["metrics"], "paper")
    saved_poses, poses = np.array(paper["poses"]), np.array(fresh["poses"])
    if saved_poses.shape != poses.shape:
        out.append(f"paper poses: shape {saved_poses.shape} saved, {poses.shape} now")
    elif not np.allclose(saved_poses, poses, rtol=0, atol=1e-6):
        step = int(np.argmax(np.abs(saved_poses - poses).max(axis=(1, 2)) > 1e-6)) * EVERY
        out.append(f"paper poses: the closed loop departs from the saved one by step {step}")
    return out


def _cell(values: list[float], digits: int) -> str:
    return f"{np.mean(values):.{digits}f}"


def page_text() -> str:
    """The page, from the saved files."""
    smoke = json.loads((DATA / "smoke.json").read_text())
    paper = json.loads((DATA / "paper_run.json").read_text())
    s = smoke["stamp"]
    lines = [
        "# Reference results: the smoke suite and the paper run",
        "",
        "Generated by `python studies/reference_results.py page` from "
        "`docs/results/data/reference/`; do not edit by hand. "
        "`tests/test_reference_results.py` reruns both and fails when these files disagree "
        "with the code (counts exact, other numbers to 1e-6, the paper run's closed loop to "
        "1e-6 map units every 25 steps), so a change of behaviour shows up in the commit "
        "that makes it.",
        "",
        f"## `{smoke['command']}`",
        "",
        "| policy | goals | collisions / episode | mean position error |",
        "|---|---|---|---|",
    ]
    for policy in SMOKE:
        rows = [r for r in smoke["rows"] if r["policy"] == policy]
        goals = sum(bool(r["goal_reached"]) for r in rows)
        collisions = _cell([r["collisions"] for r in rows], 2)
        lines.append(f"| `{policy}` | {goals} / {len(rows)} | {collisions} | "
                     f"{_cell([r['mean_pos_error'] for r in rows], 3)} |")  # fmt: skip
    m = paper["metrics"]
    lines += [
        "",
        f"Collected at: commit {s['commit']}, {s['date']}, {s['machine']}.",
        "",
        f"## `{paper['command']}`",
        "",
        f"Goal reached: {m['goal_reached']}, at {m['time_to_goal_s']:.1f} s ({m['steps']} "
        f"steps); collisions: {m['collisions']}; minimum clearance {m['min_clearance']:.3f}; "
        f"mean position error {m['mean_pos_error']:.4f}, mean heading error "
        f"{m['mean_abs_heading_error_deg']:.3f} deg.",
        "",
        f"Collected at: commit {paper['stamp']['commit']}, {paper['stamp']['date']}, "
        f"{paper['stamp']['machine']}.",
        "",
    ]
    return "\n".join(lines)


def page() -> Path:
    """Writes :data:`PAGE` from the saved files."""
    PAGE.write_text(page_text())
    return PAGE


def cli() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("collect", "page", "check"))
    args = parser.parse_args()
    if args.what == "collect":
        collect()
        print(page())
        return 0
    if args.what == "page":
        print(page())
        return 0
    differences = check()
    print("\n".join(differences) or "the saved reference results hold")
    return 1 if differences else 0


if __name__ == "__main__":
    sys.exit(cli())
