"""The results page of learning from the reward (``docs/results/learning.md``), generated
from saved runs so that it cannot drift from them.

    # after `vform train ... --out RUN` and `vform compare ... --out CMP` (one per suite):
    python studies/learning_results.py collect ppo_s0 RUN CMP [CMP ...]
    python studies/learning_results.py collect dmpc - CMP        # a policy with no training
    python studies/learning_results.py page

``collect`` keeps a run's ``train.json`` and each comparison's ``comparison.json`` (rows
included: every number on the page is recomputed from them) in
``docs/results/data/learning/NAME.json``, stamped with the commit, date and machine.
``page`` writes one table per suite: each group of runs (the name before ``_s<seed>``) as
the mean over its seeds with a 95 % confidence half-width (Student t), each seed below it,
and the training's wall time, throughput and contacts. Nothing on the page is typed in.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

from scipy import stats

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "results" / "data" / "learning"
PAGE = ROOT / "docs" / "results" / "learning.md"
README = ROOT / "README.md"
# The README's headline table lies between these two lines, rewritten by `page`.
HEADLINE_START = "<!-- headline: written by `python studies/learning_results.py page` -->"
HEADLINE_END = "<!-- /headline -->"
HEADLINE_GROUPS = ("dmpc", "ppo+shield", "mappo", "ppo", "pf", "random")
_SEED = re.compile(r"^(?P<group>.+)_s(?P<seed>\d+)$")


def _git(*args: str) -> str:
    out = subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT)
    return out.stdout.strip()


def stamp() -> dict:
    """Where and when: the commit (``+dirty`` with uncommitted changes), date and machine."""
    dirty = "+dirty" if _git("status", "--porcelain", "--untracked-files=no") else ""
    return {
        "commit": (_git("rev-parse", "--short", "HEAD") or "unknown") + dirty,
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}",
    }


def collect(name: str, run: str, comparisons: list[str], policy: str | None = None) -> Path:
    """Writes ``DATA/NAME.json`` from the training folder ``run`` (``-``: none) and the
    rows of ``policy`` (default: a comparison's only policy) in each comparison folder."""
    record = {"name": name, "stamp": stamp(), "train": None, "comparisons": {}}
    if run != "-":
        record["train"] = json.loads((Path(run) / "train.json").read_text())
    for folder in comparisons:
        result = json.loads((Path(folder) / "comparison.json").read_text())
        chosen = policy
        if chosen is None:
            if len(result["policies"]) != 1:
                raise SystemExit(f"{folder} compares {result['policies']}: give --policy")
            chosen = result["policies"][0]
        if chosen not in result["policies"]:
            raise SystemExit(f"{folder} has no policy {chosen!r} ({result['policies']})")
        record["comparisons"][result["suite"]] = {
            "suite": result["suite"],
            "policy": chosen,
            "command": result.get("command"),
            "entries": result["entries"],
            "rows": [row for row in result["rows"] if row["policy"] == chosen],
        }
    DATA.mkdir(parents=True, exist_ok=True)
    path = DATA / f"{name}.json"
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def metrics(comparison: dict) -> dict:
    """Goals, collisions per episode and mean position error, from the rows."""
    rows = comparison["rows"]
    return {
        "goals": sum(bool(r["goal_reached"]) for r in rows),
        "episodes": len(rows),
        "collisions": sum(r["collisions"] for r in rows) / len(rows),
        "mean_pos_error": sum(r["mean_pos_error"] for r in rows) / len(rows),
    }


def _mean_ci(values: list[float]) -> tuple[float, float | None]:
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    return mean, float(stats.t.ppf(0.975, len(values) - 1) * sd / math.sqrt(len(values)))


def _fmt(mean: float, half: float | None, digits: int) -> str:
    text = f"{mean:.{digits}f}"
    return text if half is None else f"{text} ± {half:.{digits}f}"


def _training(train: dict | None) -> dict:
    if train is None:
        return {"wall": "—", "rate": "—", "contacts": "—"}
    wall = train["wall_time_s"]
    envs = train.get("training_envs") or {}
    contacts = envs.get("contacts")
    text = "—" if contacts is None else f"{contacts:,}"
    shield = train.get("shield")
    if shield:
        text += f" (shield changed {shield['changed_fraction']:.1%} of commands)"
    return {
        "wall": f"{wall / 60:.1f}",
        "rate": f"{train['num_timesteps'] / wall:,.0f}",
        "contacts": text,
    }


def _table(suite: str, records: list[dict]) -> list[str]:
    groups: dict[str, list[tuple[int | None, dict]]] = {}
    for record in records:
        if suite not in record["comparisons"]:
            continue
        match = _SEED.match(record["name"])
        group, seed = (match["group"], int(match["seed"])) if match else (record["name"], None)
        groups.setdefault(group, []).append((seed, record))
    if not groups:
        return []
    lines = [
        f"## `{suite}`",
        "",
        "| policy | seeds | goals | collisions / episode | mean position error | "
        "training [min] | transitions / s | training contacts |",
        "|---|---|---|---|---|---|---|---|",
    ]
    commands = []
    for group, members in sorted(groups.items(), key=lambda g: (_rank(g[0]), g[0])):
        members.sort(key=lambda m: -1 if m[0] is None else m[0])
        scored = [(seed, metrics(r["comparisons"][suite]), r) for seed, r in members]
        if len(scored) > 1:  # the mean over seeds, then each seed
            cells = []
            for key, digits in (("goals", 1), ("collisions", 2), ("mean_pos_error", 3)):
                cells.append(_fmt(*_mean_ci([m[key] for _, m, _ in scored]), digits))
            cells[0] += f" / {scored[0][1]['episodes']}"
            seeds = ", ".join(str(s) for s, _, _ in scored)
            lines.append(f"| **{group}** (mean) | {seeds} | " + " | ".join(cells) + " | | | |")
        for seed, m, record in scored:
            t = _training(record["train"])
            name = record["name"] if len(scored) > 1 else f"**{record['name']}**"
            lines.append(
                f"| {name} | {'—' if seed is None else seed} | {m['goals']} / {m['episodes']} | "
                f"{m['collisions']:.2f} | {m['mean_pos_error']:.3f} | {t['wall']} | "
                f"{t['rate']} | {t['contacts']} |"
            )
        for _, _, record in scored:
            train = record["train"]
            if train is not None and train.get("command"):
                commands.append(f"`{train['command']}`")
            command = record["comparisons"][suite].get("command")
            if command:
                commands.append(f"`{command}`")
    stamps = sorted({json.dumps(r["stamp"], sort_keys=True) for m in groups.values() for _, r in m})
    lines += ["", "Commands:", ""] + [f"- {c}" for c in dict.fromkeys(commands)]
    lines += ["", "Collected at: " + "; ".join(_stamp_text(json.loads(s)) for s in stamps), ""]
    return lines


def _rank(group: str) -> int:
    """The order of the rows: the references, the learned policies, then the ablations."""
    order = ("dmpc", "pf", "random")
    if group in order:
        return order.index(group)
    return 4 if group.startswith("abl-") else 3


def _stamp_text(s: dict) -> str:
    return f"commit {s['commit']}, {s['date']}, {s['machine']}"


def _curves() -> list[str]:
    """The learning-curve figures of ``studies/learning_curves.py`` kept beside the records
    (``DATA/../curves_*.json`` and ``figures/curves_*.png``), with their command and stamp."""
    lines = []
    for record in sorted(DATA.parent.glob("curves_*.json")):
        saved = json.loads(record.read_text())
        figure = PAGE.parent / "figures" / f"{record.stem}.png"
        lines += [f"## Learning curves: {record.stem.removeprefix('curves_')}", ""]
        if figure.is_file():
            lines += [f"![{record.stem}](figures/{figure.name})", ""]
        lines += [
            f"Each checkpoint scored on `{saved['suite']}` by `vform compare`'s scoring "
            f"(`{saved['command']}`; commit {saved['commit']}, {saved['date']}, "
            f"{saved['machine']}); the same points are in each run's TensorBoard logs "
            "(`RUN/tb/eval`).",
            "",
            "| run | transitions | goals | collisions / episode | mean position error |",
            "|---|---|---|---|---|",
        ]
        for run, points in saved["curves"].items():
            for p in points:
                lines.append(
                    f"| {Path(run).name} | {p['transitions']:,} | {p['goals']} / {p['entries']} "
                    f"| {p['collisions']:.2f} | {p['mean_pos_error']:.3f} |"
                )
        lines.append("")
    return lines


def _records() -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(DATA.glob("*.json"))]


def headline(records: list[dict] | None = None, suite: str = "standard") -> str:
    """The README's one table: :data:`HEADLINE_GROUPS` on ``suite``, the mean over seeds
    (95 % half-width) for the learned ones, stamped with where the numbers come from."""
    records = _records() if records is None else records
    groups: dict[str, list[dict]] = {}
    for record in records:
        if suite in record["comparisons"]:
            match = _SEED.match(record["name"])
            groups.setdefault(match["group"] if match else record["name"], []).append(record)
    lines = [
        "| policy | goals | collisions / episode | mean position error |",
        "|---|---|---|---|",
    ]
    stamps = set()
    for group in HEADLINE_GROUPS:
        members = groups.get(group, [])
        if not members:
            continue
        scored = [metrics(r["comparisons"][suite]) for r in members]
        cells = [
            _fmt(*_mean_ci([m[key] for m in scored]), digits) if len(scored) > 1 else
            f"{scored[0][key]:.{0 if key == 'goals' else digits}f}"
            for key, digits in (("goals", 1), ("collisions", 2), ("mean_pos_error", 3))
        ]  # fmt: skip
        seeds = f" ({len(scored)} seeds)" if len(scored) > 1 else ""
        lines.append(f"| `{group}`{seeds} | {cells[0]} / {scored[0]['episodes']} | "
                     f"{cells[1]} | {cells[2]} |")  # fmt: skip
        stamps |= {json.dumps(r["stamp"], sort_keys=True) for r in members}
    lines += [
        "",
        f"`vform compare --suite {suite}` (16 frozen entries; learned policies: 10 M transitions "
        "of `vform train` defaults per seed, from the env's reward alone; `+shield`: the same "
        "PPO models through the DMPC's safety filter at evaluation). Generated by "
        "`python studies/learning_results.py page` from the saved records; every command is "
        "on the [results page](docs/results/learning.md). Collected at: "
        + "; ".join(_stamp_text(json.loads(t)) for t in sorted(stamps))
        + ".",
    ]
    return "\n".join(lines)


def write_headline(readme: Path = README) -> None:
    """Rewrites the README's headline block (between :data:`HEADLINE_START` and
    :data:`HEADLINE_END`) from the records."""
    text = readme.read_text(encoding="utf-8")
    start, end = text.index(HEADLINE_START), text.index(HEADLINE_END)
    block = f"{HEADLINE_START}\n{headline()}\n"
    readme.write_text(text[:start] + block + text[end:], encoding="utf-8")


def page_text() -> str:
    """The page, from every record in :data:`DATA`."""
    records = _records()
    suites = list(dict.fromkeys(s for r in records for s in r["comparisons"]))
    lines = [
        "# Learning from the reward: results",
        "",
        "Generated by `python studies/learning_results.py page` from the records in "
        "`docs/results/data/learning/` (each holds its run's `train.json` and the rows of its "
        "`comparison.json`); do not edit by hand. Scores are those of `vform compare`, which "
        "never read the reward. Means over seeds carry a 95 % confidence half-width "
        "(Student t); a group of one seed has none. Training contacts are the robot-robot and "
        "robot-obstacle contacts of the training envs over the whole run. The study that "
        "explains these numbers is [the diagnosis](../learning_study.md). Each training shared the "
        "2 cores with one to four other jobs of the same session: its transitions / s is what "
        "it got, not the machine's best (alone, `vform train`'s defaults reach 21,563: the "
        "study's table of targets). "
        "`abl-*` rows are the ablations of the diagnosis (3 M transitions unless their command "
        "says otherwise).",
        "",
    ]
    for suite in suites:
        lines += _table(suite, records)
    lines += _curves()
    return "\n".join(lines)


def page() -> Path:
    """Writes :data:`PAGE` from every record in :data:`DATA`, and the README's headline."""
    PAGE.write_text(page_text())
    if HEADLINE_START in README.read_text(encoding="utf-8"):
        write_headline()
    return PAGE


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    c = sub.add_parser("collect", help="keep a run and its comparisons as a record")
    c.add_argument("name", help="GROUP_sSEED, or a name of its own")
    c.add_argument("run", help="the training folder, or - for none")
    c.add_argument("comparisons", nargs="+", help="vform compare --out folders")
    c.add_argument("--policy", default=None, help="the policy spec whose rows to keep")
    sub.add_parser("page", help="write docs/results/learning.md")
    args = parser.parse_args()
    if args.what == "collect":
        print(collect(args.name, args.run, args.comparisons, args.policy))
    else:
        print(page())


if __name__ == "__main__":
    sys.exit(main())
