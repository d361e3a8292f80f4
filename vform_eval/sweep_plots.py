"""The figures of a sweep, from the content of ``sweep.json`` alone.

* :func:`plot_parameter` — for one gridded parameter, a panel per metric (goal rate,
  collisions, mean position error) against its values, a line per policy with the 95 % CI
  as error bars, the other parameters and the seeds averaged (``by_parameter``);
* :func:`plot_heatmap` — when exactly two parameters are gridded, one metric over the
  two, a panel per policy on one colour scale (``aggregates``), each cell annotated with
  its mean; a cell not run is left blank.

Pure matplotlib through ``matplotlib.figure.Figure``, as :mod:`vform_eval.plots`: no
pyplot, no global backend, no screen.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from vform_eval.sweep_folder import canonical, value_text
from vform_model.validation import is_real

__all__ = ["HEATMAP_NAME", "PARAMETER_NAME", "plot_heatmap", "plot_parameter"]

PARAMETER_NAME = "vs_{key}.png"
"""The file of :func:`plot_parameter` for parameter ``key``."""
HEATMAP_NAME = "heatmap_{metric}.png"
"""The file of :func:`plot_heatmap` for ``metric``."""
_COLOURS = matplotlib.colormaps["tab10"]


def _positions(values: Sequence) -> tuple[np.ndarray, bool]:
    """x positions of the values: the values themselves when all are numbers, else their
    indices (``True``: categorical, labelled by tick)."""
    if all(is_real(v) for v in values):
        return np.asarray(values, dtype=float), False
    return np.arange(len(values), dtype=float), True


def plot_parameter(
    path: Path,
    result: dict,
    key: str,
    metrics: Sequence[str],
    labels: Mapping[str, str],
    names: Mapping[str, str],
) -> Path:
    """A panel per metric against ``key``, a line per policy (mean, 95 % CI bars)."""
    values = result["grid"][key]
    x, categorical = _positions(values)
    where = {canonical(v): i for i, v in enumerate(values)}
    fig = Figure(figsize=(4.2 * len(metrics), 3.8))
    axes = np.atleast_1d(fig.subplots(1, len(metrics)))
    entries = result["by_parameter"][key]
    span = float(np.ptp(x)) if len(x) > 1 else 1.0
    dodge = 0.012 * (span or 1.0)
    for ax, metric in zip(axes, metrics, strict=True):
        for i, policy in enumerate(result["policies"]):
            points = [
                (where[canonical(e["value"])], e["stats"][metric])
                for e in entries
                if e["policy"] == policy and e["stats"][metric]["mean"] is not None
            ]
            if not points:
                continue
            points.sort(key=lambda item: item[0])
            # A small sideways offset per policy, so that equal values do not hide a line.
            xs = x[[j for j, _ in points]] + dodge * (i - (len(result["policies"]) - 1) / 2)
            means = np.array([s["mean"] for _, s in points])
            errors = np.array([s["ci95"] or 0.0 for _, s in points])
            if metric == "goal_reached":  # a rate's interval stays within [0, 1]
                errors = np.vstack([np.minimum(errors, means), np.minimum(errors, 1 - means)])
            ax.errorbar(
                xs,
                means,
                yerr=errors,
                marker="o",
                capsize=3,
                color=_COLOURS(i % 10),
                lw=1.4,
                label=names[policy],
            )
        if categorical:
            ax.set_xticks(x, [value_text(v) for v in values], fontsize=8)
        ax.set_xlabel(key)
        ax.set_ylabel(labels[metric])
        ax.grid(alpha=0.3)
        if metric == "goal_reached":
            ax.set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"scenario {result['scenario']}: against {key} (other parameters and seeds averaged)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


def plot_heatmap(
    path: Path,
    result: dict,
    metric: str,
    labels: Mapping[str, str],
    names: Mapping[str, str],
) -> Path:
    """``metric`` over the two gridded parameters: a panel per policy, one colour scale
    (green is better), the mean written in each cell."""
    rows_key, cols_key = list(result["grid"])
    rows, cols = result["grid"][rows_key], result["grid"][cols_key]
    row_at = {canonical(v): i for i, v in enumerate(rows)}
    col_at = {canonical(v): j for j, v in enumerate(cols)}
    policies = result["policies"]
    tables = {p: np.full((len(rows), len(cols)), np.nan) for p in policies}
    for entry in result["aggregates"]:
        mean = entry["stats"][metric]["mean"]
        if mean is not None:
            i = row_at[canonical(entry["cell"][rows_key])]
            j = col_at[canonical(entry["cell"][cols_key])]
            tables[entry["policy"]][i, j] = mean
    known = np.concatenate([t[np.isfinite(t)] for t in tables.values()])
    low, high = (float(known.min()), float(known.max())) if known.size else (0.0, 1.0)
    if metric == "goal_reached":
        low, high = 0.0, 1.0
    elif high <= low:
        low, high = low - 0.5, high + 0.5
    better = result["metrics"][metric]["better"]
    cmap = matplotlib.colormaps["RdYlGn" if better == "higher" else "RdYlGn_r"]
    cmap = cmap.with_extremes(bad="white")
    fig = Figure(
        figsize=(0.9 * len(cols) * len(policies) + 2.5, 0.6 * len(rows) + 2.2), layout="constrained"
    )
    axes = np.atleast_1d(fig.subplots(1, len(policies)))
    image = None
    for ax, policy in zip(axes, policies, strict=True):
        table = tables[policy]
        image = ax.imshow(
            np.ma.masked_invalid(table),
            origin="lower",
            cmap=cmap,
            vmin=low,
            vmax=high,
            aspect="auto",
        )
        for i in range(len(rows)):
            for j in range(len(cols)):
                if np.isfinite(table[i, j]):
                    ax.annotate(f"{table[i, j]:.3g}", (j, i), ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(cols)), [value_text(v) for v in cols], fontsize=8)
        ax.set_yticks(range(len(rows)), [value_text(v) for v in rows], fontsize=8)
        ax.set_xlabel(cols_key)
        ax.set_ylabel(rows_key)
        ax.set_title(names[policy], fontsize=9)
    fig.colorbar(image, ax=list(axes), label=labels[metric])
    fig.suptitle(f"scenario {result['scenario']}: {labels[metric]} (mean over seeds)", fontsize=10)
    fig.savefig(path, dpi=110)
    return Path(path)
