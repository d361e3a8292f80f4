"""``sweep.json`` and ``sweep.md`` of a sweep folder, from its cell files.

:func:`summarise` turns the saved episodes into the content of ``sweep.json``: the
settings, the grid, every row, and mean / 95 % CI (:func:`vform_eval.stats.aggregate`,
as ``vform compare``) per (policy, cell) and per (policy, value of each parameter) with
the other parameters and the seeds averaged; :func:`sweep_markdown` writes the tables and
:func:`write_outputs` every file, each atomically, the plots through
:mod:`vform_eval.sweep_plots`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from vform_eval.compare_report import display_names, map_line
from vform_eval.stats import METRICS, aggregate
from vform_eval.sweep_folder import canonical, value_text
from vform_eval.sweep_plots import HEATMAP_NAME, PARAMETER_NAME, plot_heatmap, plot_parameter
from vform_io.paths import write_file_atomically, write_text_atomically
from vform_model.validation import is_real

__all__ = [
    "SWEEP_FORMAT",
    "SWEPT_METRICS",
    "plot_names",
    "summarise",
    "sweep_markdown",
    "write_outputs",
]

SWEEP_FORMAT = 1
"""``vform_sweep`` in ``sweep.json``: its format."""
SWEPT_METRICS = ("goal_reached", "collisions", "mean_pos_error")
"""The metrics of the tables and plots (every metric of :data:`METRICS` is in the JSON)."""
_SHORT = {
    "goal_reached": "goal rate",
    "collisions": "collisions",
    "mean_pos_error": "mean pos error",
}


def _ordered(first: Sequence, others) -> list:
    """``first``, then the values of ``others`` not in it, by canonical JSON; numbers
    ascending instead (an axis of the tables and plots)."""
    seen = {canonical(v) for v in first}
    extra = {canonical(v): v for v in others if canonical(v) not in seen}
    values = [*first, *(extra[k] for k in sorted(extra))]
    return sorted(values, key=float) if all(is_real(v) for v in values) else values


def summarise(
    settings,
    payloads: Sequence[dict],
    policies: Sequence[str],
    grid: Mapping[str, Sequence],
    seeds: Sequence[int],
    command: str | None = None,
    backend: str = "inproc",
) -> dict:
    """The content of ``sweep.json`` from every saved episode (``payloads``: the cell
    files' content, all under ``settings``, a :class:`vform_eval.sweep.SweepSettings`);
    ``policies``, ``grid`` and ``seeds`` are the command's, listed first, before what
    earlier runs into the same folder added (numeric values ascending)."""
    keys = list(grid)
    policies = _ordered(list(policies), [p["policy"] for p in payloads])
    values = {k: _ordered(list(grid[k]), [p["cell"][k] for p in payloads]) for k in keys}
    seeds = sorted({*seeds, *(p["seed"] for p in payloads)})
    # Cells in the grid's order (the product of the values as listed), then any others.
    by_id: dict[str, dict] = {}
    for payload in payloads:
        by_id.setdefault(payload["cell_id"], {k: payload["cell"][k] for k in keys})
    rank = {k: {canonical(v): i for i, v in enumerate(values[k])} for k in keys}
    cells = sorted(by_id.items(), key=lambda item: [rank[k][canonical(item[1][k])] for k in keys])
    order = {p: i for i, p in enumerate(policies)}
    cell_rank = {cid: i for i, (cid, _) in enumerate(cells)}
    rows = sorted(
        (p["row"] for p in payloads),
        key=lambda r: (order[r["policy"]], cell_rank[r["cell_id"]], r["seed"]),
    )
    aggregates = []
    for cid, cell in cells:
        for policy in policies:
            chosen = [r for r in rows if r["policy"] == policy and r["cell_id"] == cid]
            if chosen:
                aggregates.append(
                    {
                        "policy": policy,
                        "cell_id": cid,
                        "cell": cell,
                        "seeds": [r["seed"] for r in chosen],
                        "stats": aggregate(chosen),
                    }
                )
    by_parameter = {}
    for key in keys:
        entries = []
        for policy in policies:
            for value in values[key]:
                text = canonical(value)
                chosen = [
                    r for r in rows if r["policy"] == policy and canonical(r["cell"][key]) == text
                ]
                if chosen:
                    entries.append({"policy": policy, "value": value, "stats": aggregate(chosen)})
        by_parameter[key] = entries
    result = {
        "vform_sweep": SWEEP_FORMAT,
        "scenario": settings.scenario,
        "policies": policies,
        "grid": values,
        "seeds": seeds,
        "fixed": dict(settings.fixed),
        "max_steps": settings.max_steps,
        "solver": settings.solver,
        # The whole DMPC config where a DMPC ran (what its cell files record), else null.
        "dmpc": next(
            (p["settings"]["dmpc"] for p in payloads if p["settings"]["dmpc"] is not None), None
        ),
        "command": command,
        "backend": backend,
        "episodes": len(rows),
        "metrics": {key: {"label": label, "better": better} for key, label, better in METRICS},
        "cells": [{"cell_id": cid, "cell": cell} for cid, cell in cells],
        "aggregates": aggregates,
        "by_parameter": by_parameter,
        "rows": rows,
    }
    if settings.map is not None:  # only on a user map: sweep.json files before maps hold
        result["map"] = settings.map.as_dict()
    return result


def _stat(stat: dict, digits: int = 3) -> str:
    if stat is None or stat["mean"] is None:
        return "n/a"
    text = f"{stat['mean']:.{digits}g}"
    return text if stat["ci95"] is None else f"{text} ± {stat['ci95']:.2g}"


def sweep_markdown(result: dict) -> str:
    """``sweep.md``: one row per cell (goal rate, collisions, mean position error per
    policy), then each parameter with the others averaged."""
    policies = result["policies"]
    names = display_names(policies)
    keys = list(result["grid"])
    fixed = ", ".join(f"`{k}={value_text(v)}`" for k, v in result["fixed"].items()) or "none"
    where = "map" if "map" in result else "scenario"
    lines = [
        f"# Parameter sweep on {where} `{result['scenario']}`",
        "",
        f"{len(policies)} policies x {len(result['cells'])} cells x {len(result['seeds'])} "
        f"seeds ({', '.join(map(str, result['seeds']))}): {result['episodes']} episodes; "
        f"episode cap: {result['max_steps'] or 'the scenario’s own'}; fixed env options: "
        f"{fixed}. Mean ± 95 % CI half-width over the seeds (Student t; Wilson for the goal "
        "rate).",
        "",
    ]
    if result["command"]:
        lines += [f"Command: `{result['command']}`", ""]
    if "map" in result:
        lines += [map_line(result["map"]), ""]
    renamed = [f"`{names[p]}` = `{p}`" for p in policies if names[p] != p]
    if renamed:
        lines += ["Policies: " + ", ".join(renamed), ""]
    columns = [(m, p) for m in SWEPT_METRICS for p in policies]
    header = [*keys, *(f"{_SHORT[m]} ({names[p]})" for m, p in columns)]
    lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    stats = {(a["policy"], a["cell_id"]): a["stats"] for a in result["aggregates"]}
    for entry in result["cells"]:
        cells = [value_text(entry["cell"][k]) for k in keys]
        for metric, policy in columns:
            stat = stats.get((policy, entry["cell_id"]))
            cells.append(_stat(stat[metric]) if stat else "—")
        lines.append("| " + " | ".join(cells) + " |")
    for key in keys:
        lines += ["", f"## Against `{key}` (other parameters and seeds averaged)", ""]
        header = [key, *(f"{_SHORT[m]} ({names[p]})" for m, p in columns)]
        lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
        marginal = {
            (e["policy"], canonical(e["value"])): e["stats"] for e in result["by_parameter"][key]
        }
        for value in result["grid"][key]:
            cells = [value_text(value)]
            for metric, policy in columns:
                stat = marginal.get((policy, canonical(value)))
                cells.append(_stat(stat[metric]) if stat else "—")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_names(result: dict) -> list[str]:
    """The figures :func:`write_outputs` draws for ``result``: one per parameter, and a
    heat map per swept metric when exactly two parameters are gridded."""
    keys = list(result["grid"])
    names = [PARAMETER_NAME.format(key=key) for key in keys]
    if len(keys) == 2:
        names += [HEATMAP_NAME.format(metric=metric) for metric in SWEPT_METRICS]
    return names


def write_outputs(out: Path, result: dict, plots: bool = True) -> None:
    """Writes ``sweep.json``, ``sweep.md`` and (``plots``) the figures into ``out``, each
    atomically; without ``plots``, figures an earlier run drew there are removed, so that
    none shows other data than ``sweep.json``."""
    out = Path(out)
    write_text_atomically(out / "sweep.json", json.dumps(result, indent=1, allow_nan=False) + "\n")
    write_text_atomically(out / "sweep.md", sweep_markdown(result))
    if not plots:
        for name in plot_names(result):
            (out / name).unlink(missing_ok=True)
        return
    labels = {key: label for key, label, _ in METRICS}
    names = display_names(result["policies"])
    keys = list(result["grid"])
    for key in keys:
        write_file_atomically(
            out / PARAMETER_NAME.format(key=key),
            lambda path, key=key: plot_parameter(path, result, key, SWEPT_METRICS, labels, names),
        )
    if len(keys) == 2:
        for metric in SWEPT_METRICS:
            write_file_atomically(
                out / HEATMAP_NAME.format(metric=metric),
                lambda path, metric=metric: plot_heatmap(path, result, metric, labels, names),
            )
