"""``comparison.md``: a comparison's tables, from the content of ``comparison.json``.

Also the policies' short display names of tables and plots (:func:`display_names`, from
:attr:`vform_eval.policies.PolicySpec.short_name`), and a user map's line (:func:`map_line`,
which ``sweep.md`` shows too).
"""

from __future__ import annotations

from collections.abc import Sequence

from vform_eval.policies import PolicySpec
from vform_eval.stats import METRICS

__all__ = ["comparison_markdown", "display_names", "map_line"]


def display_names(policies: Sequence[str]) -> dict[str, str]:
    """Short labels for tables and plots: ``ppo:runs/ppo_open/model.zip`` -> ``ppo:ppo_open``
    (the full spec where two would collide)."""
    short = {spec: PolicySpec.parse(spec).short_name for spec in policies}
    if len(set(short.values())) < len(short):
        return {spec: spec for spec in policies}
    return short


def _cell(stat: dict, digits: int = 3) -> str:
    if stat["mean"] is None:
        return "n/a"
    text = f"{stat['mean']:.{digits}g}"
    return text if stat["ci95"] is None else f"{text} ± {stat['ci95']:.2g}"


def _label(entry: dict) -> str:
    """An entry's label; comparison.json files written before entries had names lack it."""
    return entry.get("label", f"{entry['scenario']}/{entry['seed']}")


def map_line(task: dict) -> str:
    """A map entry's task (:meth:`vform_eval.map_task.MapTask.as_dict`) as one line."""
    clearance = "3 x the length scale" if task["clearance"] is None else f"{task['clearance']:g}"
    heading = "the path's" if task["goal_heading"] is None else f"{task['goal_heading']:g} deg"
    start, goal = (",".join(f"{v:g}" for v in task[k]) for k in ("start", "goal"))
    return (
        f"Map: `{task['file']}` (grid sha256 `{task['grid_sha256'][:16]}`), start {start}, "
        f"goal {goal}, planning clearance {clearance}, final heading {heading}."
    )


def comparison_markdown(result: dict) -> str:
    """``comparison.md``: the overall table, then the main metrics per entry."""
    policies = result["policies"]
    names = display_names(policies)
    maps = [entry["map"] for entry in result["entries"] if "map" in entry]
    where = f"map `{result['suite']}`" if maps else f"suite `{result['suite']}`"
    lines = [
        f"# Policy comparison on {where}",
        "",
        f"{len(result['entries'])} entries x {result['episodes_per_entry']} episode(s) per "
        f"policy; episode cap: {result['max_steps'] or 'the entries’ own'}; "
        "mean ± 95 % CI half-width (Student t; Wilson for the goal rate).",
        "",
    ]
    if result["command"]:
        lines += [f"Command: `{result['command']}`", ""]
    for task in {m["grid_sha256"]: m for m in maps}.values():
        lines += [map_line(task), ""]
    renamed = [f"`{names[p]}` = `{p}`" for p in policies if names[p] != p]
    if renamed:
        lines += ["Policies: " + ", ".join(renamed), ""]
    keys = [key for key, _, _ in METRICS]
    labels = {key: f"{label} ({better})" for key, label, better in METRICS}
    lines += ["| policy | " + " | ".join(labels[k] for k in keys) + " |"]
    lines += ["|---" * (len(keys) + 1) + "|"]
    for p in policies:
        agg = result["aggregates"][p]
        digits = {"compute_time_per_step_s": 2}
        cells = " | ".join(_cell(agg[k], digits.get(k, 3)) for k in keys)
        lines.append(f"| {names[p]} | {cells} |")
    lines += _extras(result, policies, names)
    main = ("mean_pos_error", "collisions", "goal_reached")
    lines += ["", "## Per entry", ""]
    lines += ["| entry | policy | " + " | ".join(labels[k] for k in main) + " |"]
    lines += ["|---" * (len(main) + 2) + "|"]
    for entry in result["entries"]:
        label = _label(entry)
        for p in policies:
            agg = result["per_entry"][p][label]
            cells = " | ".join(_cell(agg[k]) for k in main)
            lines.append(f"| {label} | {names[p]} | {cells} |")
    lines += ["", "## Entries", "", "| entry | content hash | max steps |", "|---|---|---|"]
    for entry in result["entries"]:
        lines.append(
            f"| {_label(entry)} | `{entry['content_hash'][:16]}` | "
            f"{entry['max_steps'] or 'scenario'} |"
        )
    return "\n".join(lines) + "\n"


# Figures only some policies have (vform_eval.stats.episode_row): their means over episodes.
_EXTRAS = (
    ("messages_per_step", "messages / step", 1),
    ("rounds_per_step", "communication rounds / step", 1),
    ("shield_changed_fraction", "commands the shield changed [fraction]", 3),
)


def _extras(result: dict, policies: list[str], names: dict) -> list[str]:
    """A table of the architectures' traffic and the shields' interventions, for the
    policies that have them (none: no table)."""
    rows = []
    for p in policies:
        values = {}
        for key, _, _ in _EXTRAS:
            got = [r[key] for r in result["rows"] if r["policy"] == p and r.get(key) is not None]
            values[key] = sum(got) / len(got) if got else None
        if any(v is not None for v in values.values()):
            rows.append((p, values))
    if not rows:
        return []
    lines = ["", "| policy | " + " | ".join(label for _, label, _ in _EXTRAS) + " |"]
    lines += ["|---" * (len(_EXTRAS) + 1) + "|"]
    for p, values in rows:
        cells = " | ".join(
            "-" if values[key] is None else f"{values[key]:.{digits}f}"
            for key, _, digits in _EXTRAS
        )
        lines.append(f"| {names[p]} | {cells} |")
    return lines
