"""Statistics of a comparison: one row of metrics per episode, and means with 95 %
confidence intervals over rows (Student-t on the mean; Wilson for the goal-reached rate).

This module owns the list of compared metrics (:data:`METRICS`: key, label, which way is
better) that :mod:`vform_eval.compare`, its tables and its bar plots all read; each row's
numbers come from :meth:`vform_eval.record.EpisodeRecord.metrics`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.special import stdtrit

from vform_eval.record import EpisodeRecord

__all__ = ["METRICS", "aggregate", "episode_row", "interval"]

# (key, label, better): "lower" or "higher" is better, for the tables.
METRICS = (
    ("mean_pos_error", "mean position error [map units]", "lower"),
    ("max_pos_error", "max position error [map units]", "lower"),
    ("mean_abs_heading_error_deg", "mean abs heading error [deg]", "lower"),
    ("collisions", "collisions per episode", "lower"),
    ("min_clearance", "min obstacle clearance [map units]", "higher"),
    ("goal_reached", "goal reached [fraction]", "higher"),
    ("time_to_goal_s", "time to goal [s]", "lower"),
    ("control_effort", "control effort (mean squared command)", "lower"),
    ("compute_time_per_step_s", "compute time per step [s]", "lower"),
    ("mean_reward", "mean reward per robot-step", "higher"),
)


def episode_row(record: EpisodeRecord, policy: str, entry, episode: int) -> dict:
    """One row of ``comparison.json``: the episode's metrics, plain and JSON-safe
    (``entry``: the :class:`vform_env.suites.SuiteEntry` it ran on)."""
    m = record.metrics()
    return {
        "policy": policy,
        "entry": entry.label,
        "scenario": entry.scenario,
        "episode": episode,
        "seed": entry.seed + episode,
        "steps": m["steps"],
        "mean_pos_error": m["mean_pos_error"],
        "max_pos_error": max(r["pos_error"]["max"] for r in m["robots"].values()),
        "mean_abs_heading_error_deg": m["mean_abs_heading_error_deg"],
        "collisions": m["collisions"],
        "min_clearance": m["min_clearance"],
        "goal_reached": bool(m["goal_reached"]),
        "time_to_goal_s": m["time_to_goal_s"],
        "control_effort": m.get("control_effort", 0.0),
        "compute_time_per_step_s": m["compute_time_per_step_s"],
        # Over the robots flying at each step: a failed robot's padded zeros are not rewards.
        "mean_reward": float(record.rewards[record.flying()[:-1]].mean())
        if record.rewards.size
        else 0.0,
        # Not compared metrics (None where a policy has none): an MPC architecture's traffic
        # and the share of a shielded policy's commands its shield changed.
        "messages_per_step": _meta_value(record, "traffic", "messages_per_step"),
        "rounds_per_step": _meta_value(record, "traffic", "rounds_per_step"),
        "shield_changed_fraction": _meta_value(record, "shield", "changed_fraction"),
    }


def _meta_value(record: EpisodeRecord, group: str, key: str) -> float | None:
    value = (record.meta.get(group) or {}).get(key)
    return None if value is None or not math.isfinite(value) else float(value)


def interval(values: list[float], binary: bool = False) -> dict:
    """``{n, mean, std, ci95}`` of ``values``; ``ci95`` is the interval's half-width
    (``None`` for a single value), Wilson's for 0/1 values with ``binary``."""
    n = len(values)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "ci95": None}
    x = np.asarray(values, dtype=float)
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if n > 1 else 0.0
    if binary:
        # Wilson score interval, as a half-width around the mean for uniform display.
        z = 1.959963984540054
        centre = (mean + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(mean * (1 - mean) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        low, high = max(0.0, centre - half), min(1.0, centre + half)
        return {"n": n, "mean": mean, "std": std, "ci95": max(mean - low, high - mean)}
    # scipy.special's Student-t quantile: scipy.stats would add most of a second to every
    # `vform` start-up, since the CLI imports each subcommand.
    half = float(stdtrit(n - 1, 0.975) * std / math.sqrt(n)) if n > 1 else None
    return {"n": n, "mean": mean, "std": std, "ci95": half}


def aggregate(rows: Sequence[dict]) -> dict:
    """Mean, standard deviation and 95 % CI half-width of every metric over ``rows``."""
    out = {}
    for key, _, _ in METRICS:
        values = [row[key] for row in rows if row[key] is not None]
        out[key] = interval([float(v) for v in values], binary=key == "goal_reached")
    return out
