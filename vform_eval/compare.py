"""Every policy on the same frozen suite entries, scored by the same code (``vform compare``).

For each entry of a suite (:mod:`vform_env.suites`) and each ``k < episodes``, every policy
drives one episode with reset seed ``entry.seed + k`` (the random policy is seeded the same
way), recorded by :func:`vform_eval.rollout.record_episode` and scored by
:meth:`vform_eval.record.EpisodeRecord.metrics`. :func:`compare` returns, and writes to ``out``:

* ``comparison.json`` — one row per (policy, entry, episode), aggregates per policy and
  per (policy, entry) with 95 % confidence intervals, the entries with their content
  hashes, the settings and the exact command;
* ``comparison.md`` — the same as tables;
* ``bars_<metric>.png`` — a bar per policy with its confidence interval;
* ``trajectories_<entry>-<seed>.png`` — the map with each policy's paths (episode 0).

The entries may instead be map entries (:class:`vform_eval.map_task.MapEntry`, ``vform
compare --map``): one scenario planned on a user's map, an entry per seed, recorded with
the map file and its grid's hash; the rows, aggregates and files are those of a suite.

``out`` is a *comparison folder*, created or replaced whole like a run folder
(:mod:`vform_eval.safe_output`): checked before the first episode (never ``.``, a parent of
the current directory, the home directory or a folder above it, ``/``, a symbolic link or
a file), assembled in a hidden ``.NAME.partial-PID-TOKEN`` sibling and swapped in when
complete. An existing folder is replaced only with ``overwrite``, and only if ``vform
compare`` wrote it (:func:`comparison_refusal`: a ``comparison.json`` with the keys every
release wrote, and nothing but the files above) or it is empty.

Confidence intervals: Student-t on the mean over episodes (over entries and seeds for the
overall aggregate); Wilson for the goal-reached rate. ``time_to_goal_s`` is averaged over
the episodes that reached the goal; ``min_clearance`` is ``null`` on a map without
obstacles. A ``None`` cap keeps each entry's own episode length.

Backends: ``"inproc"`` runs the episodes one after another in this process;
``"ray"`` (:mod:`vform_eval.ray_backend`, the ``rllib`` extra) runs each as a Ray task
that builds its own env and policy from the entry, the spec and the seed, and returns the
same rows (timings apart), in the same order.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

import vform_env
from vform_env import suites
from vform_env.suites import SuiteEntry
from vform_eval.compare_report import comparison_markdown, display_names
from vform_eval.map_task import FORMATION_FIELDS, MapEntry, formation_for, scaled_dmpc
from vform_eval.plots import plot_bars, plot_overlay
from vform_eval.policies import PolicyFactory, PolicySpec
from vform_eval.rollout import record_episode
from vform_eval.run_settings import BACKENDS, RunSettings
from vform_eval.safe_output import (
    check_output_folder,
    clean_stale,
    foreign_reason,
    staging_folder,
    swap_in,
)
from vform_eval.stats import METRICS, aggregate, episode_row

__all__ = ["BACKENDS", "Entry", "compare", "comparison_refusal", "entry_env", "run_episode"]

# The episode runners by name; "ray" is imported on use (Ray is the optional rllib extra):
# `vform compare` alone never loads Ray.
Entry = SuiteEntry | MapEntry
"""What a comparison runs on: a frozen suite entry or a scenario built on a user map."""


def entry_env(entry: Entry, max_steps: int | None, overrides: dict | None = None):
    """The env of a suite entry (built from the registry, its hash checked) or of a map
    entry (built already) under the comparison's cap and env overrides."""
    caps = [m for m in (entry.max_steps, max_steps) if m is not None]
    options = suites.entry_options(entry, overrides)  # the entry's own, e.g. its channel
    scenario = entry.built if isinstance(entry, MapEntry) else suites.build(entry)
    return vform_env.parallel_env(scenario, **{**options, "max_steps": min(caps) if caps else None})


def _check_formations(entries: Sequence[Entry], overrides: dict | None) -> None:
    """A suite entry is a frozen, hashed scenario built for its own V: flying another V on
    it would score a scenario whose map and path were sized for a formation it does not
    fly. A map entry is built for the V of the overrides (:func:`formation_for`): it must
    be that V."""
    reshaping = sorted(set(overrides or {}) & set(FORMATION_FIELDS))
    if reshaping and any(not isinstance(e, MapEntry) for e in entries):
        raise ValueError(
            f"env override(s) {', '.join(reshaping)} change the formation a frozen suite entry "
            "was built for; compare on a suite of that formation instead"
        )
    flown = formation_for(overrides or {})
    for entry in entries:
        if isinstance(entry, MapEntry) and entry.built.formation != flown:
            raise ValueError(
                f"map entry {entry.label} was built for another V ({entry.built.formation}) "
                f"than the env options fly ({flown}); build it with formation_for(overrides)"
            )


def _overlay_name(entry: Entry) -> str:
    """``trajectories_NAME-SEED.png``: the overlay of an entry (a map's name with any
    character but letters, digits, ``_`` and ``-`` as ``_``)."""
    name = re.sub(r"[^A-Za-z0-9_-]", "_", entry.name or entry.scenario)
    return f"trajectories_{name}-{entry.seed}.png"


def run_episode(entry: Entry, env, factory: PolicyFactory, spec: PolicySpec, k: int):
    """``(row, record)`` of episode ``k`` of ``spec`` on ``entry`` (reset seed
    ``entry.seed + k``, the random policy seeded alike): what both backends run."""
    seed = entry.seed + k
    record = record_episode(env, factory.make(spec, env, seed), seed=seed)
    return episode_row(record, spec.text, entry, k), record


# The keys every release of `vform compare` has written to comparison.json.
_COMPARISON_KEYS = frozenset(
    {
        "suite",
        "entries",
        "policies",
        "episodes_per_entry",
        "max_steps",
        "solver",
        "command",
        "metrics",
        "aggregates",
        "per_entry",
        "rows",
    }
)
# What `vform compare` writes into its folder: comparison.json, comparison.md, a bar chart
# per metric, an overlay per (scenario, seed).
_COMPARISON_FILES = re.compile(
    r"^(?:comparison\.json|comparison\.md|bars_[a-z0-9_]+\.png|trajectories_[A-Za-z0-9_-]+-\d+\.png)$"
)


def comparison_refusal(folder: str | os.PathLike) -> str | None:
    """Why the existing folder ``folder`` is not one ``vform compare`` wrote (and so may not
    be replaced), or ``None`` when it is: its ``comparison.json`` is a JSON object with the
    keys every release wrote, and it holds nothing but the files ``vform compare`` writes.
    An empty folder may be replaced too (with ``overwrite``, as any existing folder)."""
    folder = Path(folder)
    path = folder / "comparison.json"
    try:
        if not any(folder.iterdir()):
            return None  # an empty folder (made for the comparison): nothing in it to lose
        if path.is_symlink() or not path.is_file():
            ours = False
        else:
            content = json.loads(path.read_text(encoding="utf-8"))
            ours = isinstance(content, dict) and content.keys() >= _COMPARISON_KEYS
    except (OSError, UnicodeDecodeError, ValueError):
        ours = False
    if not ours:
        return "it is not a vform comparison folder (no comparison.json written by vform compare)"
    try:
        foreign = sorted(
            entry.name
            for entry in folder.iterdir()
            if not _COMPARISON_FILES.match(entry.name) or entry.is_symlink() or not entry.is_file()
        )
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    return foreign_reason(foreign)


def _write_folder(out: Path, result: dict, overlays: list, plots: bool, overwrite: bool) -> None:
    """Assembles the comparison folder in a hidden sibling and swaps it in at ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent)
    staging = staging_folder(out)
    try:
        (staging / "comparison.json").write_text(
            json.dumps(result, indent=1, allow_nan=False) + "\n"
        )
        (staging / "comparison.md").write_text(comparison_markdown(result))
        if plots:
            names = display_names(result["policies"])
            for key, label, _ in METRICS:
                plot_bars(staging / f"bars_{key}.png", result, key, label, names)
            for entry, env, paths in overlays:
                plot_overlay(
                    staging / _overlay_name(entry),
                    f"{entry.label}: leader (thick) and robot paths, episode 0",
                    env.reference.poses,
                    paths,
                    display_names(list(paths)),
                )
        staging.chmod(0o755)  # private while assembled; a comparison is meant to be shared
        swap_in(staging, out, overwrite, refusal=comparison_refusal)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def compare(
    suite: str | Sequence[SuiteEntry],
    policies: Sequence[str | Callable],
    episodes: int = 1,
    out: str | Path | None = None,
    name: str | None = None,
    settings: RunSettings | None = None,
    **options: Any,
) -> dict:
    """Runs every policy on every entry of ``suite`` and scores them alike.

    Args:
        suite: A suite name, or entries: suite entries and map entries
            (:class:`vform_eval.map_task.MapEntry`, ``vform compare --map``).
        policies: Policy specs (:class:`vform_eval.policies.PolicySpec`), e.g.
            ``["dmpc", "ppo:runs/ppo/model.zip", "pf", "random", "mypkg.module:MyPolicy"]``,
            or classes / factories of your own (:mod:`vform_model.policy`), each named
            ``module:qualified_name`` (``backend="ray"`` imports it by that name).
        episodes: Episodes per entry (seeds ``entry.seed + k``).
        out: The comparison folder to create (the JSON, markdown and plots); ``None``
            writes nothing. ``overwrite`` replaces one that ``vform compare`` wrote,
            holding nothing else (:func:`comparison_refusal`).
        name: What ``comparison.json`` calls the entries (its ``suite``); default: the
            suite's name, ``custom`` for entries.
        settings: How the episodes run (:class:`vform_eval.run_settings.RunSettings`: the
            cap, env overrides (not ``max_steps``: that is the cap), the DMPC's solver and
            options, saved models' checks, the backend, progress, plots, overwrite, the
            command recorded).
        **options: The same settings as keywords, instead of ``settings``.

    Returns:
        The content of ``comparison.json``.

    Everything is checked before the first episode: the policies, every saved model
    against every entry's env, and that ``out`` can be created or replaced; ``out`` is
    created only when the results are complete, by a swap.

    Raises:
        ValueError: No policies, duplicate or unknown policies, bad sizes, unknown suite.
        OutputFolderError: (a ``ValueError``) an ``out`` that may not be written or
            replaced: a protected folder (``.``, its parents, home, ``/``), a symbolic
            link, a file, a folder ``vform compare`` did not write or with other files in
            it, a name too long, a place that cannot be written.
        EnvMismatchError: A saved model was trained under other env options than an
            entry's (and ``allow_mismatch`` is False).
        UnsafeModelError: (a ``ValueError``, :mod:`baselines.safe_load`) a saved model
            vform cannot read without unpickling, and ``trust_pickle`` is False.
        FileExistsError: ``out`` exists and ``overwrite`` is False.
    """
    run = RunSettings.of(settings, options)
    max_steps, solver, backend = run.max_steps, run.solver, run.backend
    overrides, overwrite = dict(run.overrides), run.overwrite
    allow_mismatch, trust_pickle = run.allow_mismatch, run.trust_pickle
    specs = [PolicySpec.parse(p) for p in policies]
    policies = [spec.text for spec in specs]
    if not policies:
        raise ValueError("give at least one policy")
    if len(set(policies)) != len(policies):
        raise ValueError(f"policy listed twice in {policies}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if name is None:
        name = suite if isinstance(suite, str) else "custom"
    entries = list(suites.suite(suite)) if isinstance(suite, str) else list(suite)
    if not entries:
        raise ValueError("the suite has no entries")
    if out is not None:
        out = check_output_folder(
            out, overwrite, refusal=comparison_refusal, what="comparison folder"
        )
    if overrides and "max_steps" in overrides:
        raise ValueError("give the episode cap as max_steps, not as an env override")
    _check_formations(entries, overrides)
    dmpc = scaled_dmpc(dict(run.dmpc), overrides)  # the DMPC at the env's length scale
    envs = [entry_env(entry, max_steps, overrides) for entry in entries]
    # Built here for either backend: every spec and saved model is checked up front.
    factory = PolicyFactory(specs, envs, solver, dmpc, allow_mismatch, trust_pickle)
    jobs = [(i, spec, k) for i in range(len(entries)) for k in range(episodes) for spec in specs]
    if backend == "ray":
        try:
            from vform_eval.ray_backend import run_episodes as runner  # Ray: the rllib extra
        except ModuleNotFoundError as exc:
            if exc.name != "ray":
                raise
            raise ValueError("backend 'ray' needs Ray: pip install 'vform[rllib]'") from None
        results = runner(
            [(entries[i], spec.text, k) for i, spec, k in jobs],
            max_steps=max_steps,
            overrides=overrides,
            solver=solver,
            dmpc=dmpc,
            allow_mismatch=allow_mismatch,
            trust_pickle=trust_pickle,
            address=run.address,
            progress=run.progress,
        )
    else:
        results = []
        bar = tqdm(total=len(jobs), disable=not run.progress, unit="ep")
        for i, spec, k in jobs:
            bar.set_description(f"{spec.text} on {entries[i].label} #{k}")
            row, record = run_episode(entries[i], envs[i], factory, spec, k)
            # Only episode 0 is drawn: a long comparison keeps no other record.
            results.append((row, record if k == 0 else None))
            bar.update(1)
        bar.close()
    rows = [row for row, _ in results]
    overlays = [
        (
            entry,
            env,
            {
                spec.text: record
                for (j, spec, k), (_, record) in zip(jobs, results, strict=True)
                if j == i and k == 0
            },
        )
        for i, (entry, env) in enumerate(zip(entries, envs, strict=True))
    ]
    result = {
        "suite": name,
        "entries": [entry.as_dict() for entry in entries],
        "policies": policies,
        "episodes_per_entry": episodes,
        "max_steps": max_steps,
        "env_overrides": dict(overrides or {}),
        "allow_mismatch": bool(allow_mismatch),
        "solver": solver,
        "dmpc": factory.dmpc_config.to_dict(),
        "command": run.command,
        "backend": backend,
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
        _write_folder(out, result, overlays, run.plots, overwrite)
    return result
