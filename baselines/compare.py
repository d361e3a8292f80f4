"""Every policy on the same frozen suite entries, scored by the same code (``vform compare``).

For each entry of a suite (:mod:`vform_env.suites`) and each ``k < episodes``, every policy
drives one episode with reset seed ``entry.seed + k`` (the random policy is seeded the same
way), recorded by :func:`baselines.evaluate.record_episode` and scored by
:func:`baselines.evaluate.episode_metrics`. :func:`compare` returns, and writes to ``out``:

* ``comparison.json`` — one row per (policy, entry, episode), aggregates per policy and
  per (policy, entry) with 95 % confidence intervals, the entries with their content
  hashes, the settings and the exact command;
* ``comparison.md`` — the same as tables;
* ``bars_<metric>.png`` — a bar per policy with its confidence interval;
* ``trajectories_<scenario>-<seed>.png`` — the map with each policy's paths (episode 0).

Confidence intervals: Student-t on the mean over episodes (over entries and seeds for the
overall aggregate); Wilson for the goal-reached rate. ``time_to_goal_s`` is averaged over
the episodes that reached the goal; ``min_clearance`` is ``null`` on a map without
obstacles. A ``None`` cap keeps each entry's own episode length.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from scipy.special import stdtrit
from tqdm import tqdm

import vform_env
from baselines.evaluate import EpisodeRecord, episode_metrics, record_episode
from baselines.policies import load_trained, make_policy
from baselines.safe_output import check_writable_folder
from vform_env import suites
from vform_env.formation import FormationSpec
from vform_env.plots import plot_map
from vform_env.suites import SuiteEntry

__all__ = ["METRICS", "aggregate", "compare", "comparison_markdown", "display_names", "episode_row"]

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
_COLOURS = matplotlib.colormaps["tab10"]
_KINDS = ("dmpc", "pf", "random", "ppo", "sac")


def episode_row(record: EpisodeRecord, policy: str, entry: SuiteEntry, episode: int) -> dict:
    """One row of ``comparison.json``: the episode's metrics, plain and JSON-safe."""
    m = episode_metrics(record)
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
        "mean_reward": float(record.rewards.mean()) if record.rewards.size else 0.0,
    }


def _interval(values: list[float], binary: bool = False) -> dict:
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
        out[key] = _interval([float(v) for v in values], binary=key == "goal_reached")
    return out


def _entry_env(entry: SuiteEntry, max_steps: int | None, overrides: dict | None = None):
    caps = [m for m in (entry.max_steps, max_steps) if m is not None]
    return vform_env.parallel_env(
        suites.build(entry), **{**(overrides or {}), "max_steps": min(caps) if caps else None}
    )


class _Policies:
    """Builds each policy per episode, loading a saved SB3 model only once."""

    def __init__(self, solver: str, allow_mismatch: bool = False) -> None:
        self.solver = solver
        self.allow_mismatch = allow_mismatch
        self._models: dict[str, object] = {}

    def check(self, specs: Sequence[str], envs: Sequence) -> None:
        """Fails before any episode runs: unknown names, missing models, and models trained
        under other env options than any entry's (:func:`baselines.policies.
        check_env_options`) or with other spaces."""
        for spec in specs:
            kind, _, path = spec.partition(":")
            if kind not in _KINDS or (kind in ("ppo", "sac")) != bool(path):
                make_policy(spec, envs[0], solver=self.solver)  # raises the registry's message
                raise ValueError(f"policy {spec!r}: only ppo and sac take a :PATH")
            if kind in ("ppo", "sac"):
                self._models[spec] = load_trained(spec, envs, self.allow_mismatch).model

    def make(self, spec: str, env, seed: int):
        kind = spec.partition(":")[0]
        if kind not in ("ppo", "sac"):
            return make_policy(spec, env, solver=self.solver, seed=seed)
        from baselines.sb3 import SB3Policy

        if spec not in self._models:
            self._models[spec] = make_policy(spec, env, allow_mismatch=self.allow_mismatch).model
        return SB3Policy.bind(self._models[spec], env, kind, spec)


def _check_replaceable(path: Path, overwrite: bool) -> None:
    """An existing ``comparison.json`` is replaced only with ``overwrite``, and only if it
    is one ``vform compare`` wrote (a user's file of that name is never lost)."""
    if not path.exists():
        return
    if not overwrite:
        raise FileExistsError(f"{path} exists (pass --overwrite)")
    try:
        content = json.loads(path.read_text(encoding="utf-8"))
        ours = isinstance(content, dict) and {"suite", "policies", "rows"} <= content.keys()
    except (OSError, UnicodeDecodeError, ValueError):
        ours = False
    if not ours:
        raise ValueError(f"refusing to replace {path}: vform compare did not write it")


def compare(
    suite: str | Sequence[SuiteEntry],
    policies: Sequence[str],
    episodes: int = 1,
    out: str | Path | None = None,
    max_steps: int | None = None,
    overrides: dict | None = None,
    solver: str = "sqp",
    command: str | None = None,
    plots: bool = True,
    progress: bool = False,
    overwrite: bool = False,
    allow_mismatch: bool = False,
) -> dict:
    """Runs every policy on every entry of ``suite`` and scores them alike.

    Args:
        suite: A suite name or its entries.
        policies: Policy specs (:func:`baselines.policies.make_policy`), e.g.
            ``["dmpc", "ppo:runs/ppo/model.zip", "pf", "random"]``.
        episodes: Episodes per entry (seeds ``entry.seed + k``).
        out: Folder for the JSON, markdown and plots; ``None`` writes nothing.
        max_steps: Cap on every episode's length (control steps).
        overrides: :class:`vform_env.EnvConfig` options for every episode (``max_steps``
            is set by the cap above).
        solver: The DMPC backend.
        command: The command line, recorded in the outputs.
        plots: Write the figures.
        progress: Show a progress bar.
        overwrite: Replace an existing ``out/comparison.json`` (only one that ``vform
            compare`` wrote).
        allow_mismatch: Let saved models drive entries built with other env options than
            their ``train.json`` records (a warning lists the differences).

    Returns:
        The content of ``comparison.json``.

    Everything is checked before the first episode: the policies, every saved model
    against every entry's env, and that ``out`` can be written; ``out`` is created only
    when the results are written.

    Raises:
        ValueError: No policies, duplicate or unknown policies, bad sizes, unknown suite, an
            ``out`` that cannot be written or holds a ``comparison.json`` vform did not
            write.
        EnvMismatchError: A saved model was trained under other env options than an
            entry's (and ``allow_mismatch`` is False).
        FileExistsError: ``out/comparison.json`` exists and ``overwrite`` is False.
    """
    policies = list(policies)
    if not policies:
        raise ValueError("give at least one policy")
    if len(set(policies)) != len(policies):
        raise ValueError(f"policy listed twice in {policies}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    name = suite if isinstance(suite, str) else "custom"
    entries = list(suites.suite(suite)) if isinstance(suite, str) else list(suite)
    if not entries:
        raise ValueError("the suite has no entries")
    if out is not None:
        out = Path(out)
        check_writable_folder(out)
        _check_replaceable(out / "comparison.json", overwrite)
    if overrides and "max_steps" in overrides:
        raise ValueError("give the episode cap as max_steps, not as an env override")
    # A suite entry is a frozen, hashed scenario built for its own V; flying another V on it
    # would score a scenario whose map and path were sized for a formation it does not fly.
    reshaping = sorted(set(overrides or {}) & {f.name for f in dataclasses.fields(FormationSpec)})
    if reshaping:
        raise ValueError(
            f"env override(s) {', '.join(reshaping)} change the formation a frozen suite entry "
            "was built for; compare on a suite of that formation instead"
        )
    envs = [_entry_env(entry, max_steps, overrides) for entry in entries]
    builder = _Policies(solver, allow_mismatch)
    builder.check(policies, envs)
    rows, overlays = [], []
    bar = tqdm(total=len(entries) * episodes * len(policies), disable=not progress, unit="ep")
    for entry, env in zip(entries, envs, strict=True):
        paths = {}
        for k in range(episodes):
            seed = entry.seed + k
            for spec in policies:
                bar.set_description(f"{spec} on {entry.label} #{k}")
                record = record_episode(env, builder.make(spec, env, seed), seed=seed)
                rows.append(episode_row(record, spec, entry, k))
                if k == 0:
                    paths[spec] = record
                bar.update(1)
        overlays.append((entry, env, paths))
    bar.close()
    result = {
        "suite": name,
        "entries": [asdict(entry) for entry in entries],
        "policies": policies,
        "episodes_per_entry": episodes,
        "max_steps": max_steps,
        "env_overrides": dict(overrides or {}),
        "allow_mismatch": bool(allow_mismatch),
        "solver": solver,
        "command": command,
        "metrics": {key: {"label": label, "better": better} for key, label, better in METRICS},
        "aggregates": {p: aggregate([r for r in rows if r["policy"] == p]) for p in policies},
        "per_entry": {
            p: {
                e.label: aggregate([r for r in rows if r["policy"] == p and r["entry"] == e.label])
                for e in entries
            }
            for p in policies
        },
        "rows": rows,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "comparison.json").write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
        (out / "comparison.md").write_text(comparison_markdown(result))
        if plots:
            for key, label, _ in METRICS:
                plot_bars(out / f"bars_{key}.png", result, key, label)
            for entry, env, paths in overlays:
                plot_overlay(
                    out / f"trajectories_{entry.scenario}-{entry.seed}.png", entry, env, paths
                )
    return result


def display_names(policies: Sequence[str]) -> dict[str, str]:
    """Short labels for tables and plots: ``ppo:runs/ppo_open/model.zip`` -> ``ppo:ppo_open``
    (the full spec where two would collide)."""
    short = {}
    for spec in policies:
        kind, _, path = spec.partition(":")
        if not path:
            short[spec] = spec
            continue
        where = Path(path)
        label = where.parent.name if where.name == "model.zip" else where.stem
        short[spec] = f"{kind}:{label}" if label else spec
    if len(set(short.values())) < len(short):
        return {spec: spec for spec in policies}
    return short


def _cell(stat: dict, digits: int = 3) -> str:
    if stat["mean"] is None:
        return "n/a"
    text = f"{stat['mean']:.{digits}g}"
    return text if stat["ci95"] is None else f"{text} ± {stat['ci95']:.2g}"


def comparison_markdown(result: dict) -> str:
    """``comparison.md``: the overall table, then the main metrics per entry."""
    policies = result["policies"]
    names = display_names(policies)
    lines = [
        f"# Policy comparison on suite `{result['suite']}`",
        "",
        f"{len(result['entries'])} entries x {result['episodes_per_entry']} episode(s) per "
        f"policy; episode cap: {result['max_steps'] or 'the entries’ own'}; "
        "mean ± 95 % CI half-width (Student t; Wilson for the goal rate).",
        "",
    ]
    if result["command"]:
        lines += [f"Command: `{result['command']}`", ""]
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
    main = ("mean_pos_error", "collisions", "goal_reached")
    lines += ["", "## Per entry", ""]
    lines += ["| entry | policy | " + " | ".join(labels[k] for k in main) + " |"]
    lines += ["|---" * (len(main) + 2) + "|"]
    for entry in result["entries"]:
        label = f"{entry['scenario']}/{entry['seed']}"
        for p in policies:
            agg = result["per_entry"][p][label]
            cells = " | ".join(_cell(agg[k]) for k in main)
            lines.append(f"| {label} | {names[p]} | {cells} |")
    lines += ["", "## Entries", "", "| entry | content hash | max steps |", "|---|---|---|"]
    for entry in result["entries"]:
        lines.append(
            f"| {entry['scenario']}/{entry['seed']} | `{entry['content_hash'][:16]}` | "
            f"{entry['max_steps'] or 'scenario'} |"
        )
    return "\n".join(lines) + "\n"


def plot_bars(path: Path, result: dict, key: str, label: str) -> Path:
    """One bar per policy: the metric's mean, with its 95 % CI as the error bar."""
    policies = result["policies"]
    stats = [result["aggregates"][p][key] for p in policies]
    means = [s["mean"] if s["mean"] is not None else 0.0 for s in stats]
    errors = [s["ci95"] if s["ci95"] is not None else 0.0 for s in stats]
    fig = Figure(figsize=(max(4.0, 1.2 * len(policies) + 1.5), 3.6))
    ax = fig.subplots()
    x = np.arange(len(policies))
    ax.bar(x, means, yerr=errors, capsize=4, color=[_COLOURS(i % 10) for i in x])
    for i, s in enumerate(stats):
        if s["mean"] is None:
            ax.annotate("n/a", (i, 0), ha="center", va="bottom")
    names = display_names(policies)
    ax.set_xticks(x, [names[p] for p in policies], fontsize=8)
    ax.set_ylabel(label)
    ax.set_title(f"{label} — suite {result['suite']}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


def plot_overlay(path: Path, entry: SuiteEntry, env, records: dict[str, EpisodeRecord]) -> Path:
    """The entry's map and reference with each policy's leader (thick) and robot paths."""
    names = display_names(list(records))
    grid = env.grid
    fig = Figure(figsize=(9, 9 * grid.shape[0] / max(grid.shape[1], 1) + 0.8))
    ax = fig.subplots()
    plot_map(ax, grid, env.scenario.extra_obstacles)
    reference = env.reference.poses
    ax.plot(reference[:, 0], reference[:, 1], "--", color="black", lw=1, label="reference")
    for i, (spec, record) in enumerate(records.items()):
        colour = _COLOURS(i % 10)
        for j in range(record.poses.shape[1]):
            leader = j == record.leader
            ax.plot(
                record.poses[:, j, 0],
                record.poses[:, j, 1],
                color=colour,
                lw=2.0 if leader else 0.8,
                alpha=1.0 if leader else 0.6,
                label=names[spec] if leader else None,
            )
        ax.plot(*record.poses[-1, :, :2].T, "o", color=colour, ms=3)
    # Short (capped) episodes cover a corner of the map: zoom on where the robots went.
    visited = np.concatenate([r.poses[:, :, :2].reshape(-1, 2) for r in records.values()])
    if len(visited):
        xmin, xmax, ymin, ymax = grid.extent
        low, high = visited.min(axis=0) - 5.0, visited.max(axis=0) + 5.0
        ax.set_xlim(max(xmin, low[0]), min(xmax, high[0]))
        ax.set_ylim(max(ymin, low[1]), min(ymax, high[1]))
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{entry.label}: leader (thick) and robot paths, episode 0")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
