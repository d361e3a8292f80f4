"""Parameter sweeps (``vform sweep``): policies on a scenario over a grid of env options.

A *grid* maps :class:`vform_env.EnvConfig` fields to the values to try; its *cells* are
their cartesian product. Every (policy, cell, seed) is one episode
(:func:`vform_eval.sweep_episode.run_cell`: the scenario built for the seed and the cell's
V, the fixed options and the cell's, a row with every metric ``vform compare`` scores).

Every finished episode is saved at once as its own file in the sweep folder
(:mod:`vform_eval.sweep_folder`), so a sweep is resumable: a rerun loads the episodes
already saved instead of running them, and refuses to mix in any saved under other
settings (:class:`vform_eval.sweep_episode.SweepSettings`: scenario or user map, fixed
options, cap, DMPC options, gridded keys) or on a scenario whose content hash changed.
``sweep.json``, ``sweep.md`` and the plots are rewritten at the end from every cell file in
the folder (:mod:`vform_eval.sweep_report`, :mod:`vform_eval.sweep_plots`).

Backends: ``"inproc"`` runs the episodes one after another here; ``"ray"``
(:mod:`vform_eval.sweep_ray`, the ``rllib`` extra) as Ray tasks, each saved as it returns."""

from __future__ import annotations

import contextlib
import difflib
import itertools
import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

import vform_env
from vform_env import scenarios
from vform_eval.map_task import MapTask, scaled_dmpc
from vform_eval.policies import PolicyFactory, PolicySpec, dmpc_config
from vform_eval.run_settings import BACKENDS, RunSettings
from vform_eval.sweep_episode import Job, SweepSettings, episode_env, run_cell
from vform_eval.sweep_folder import (
    canonical,
    cell_file_name,
    cell_label,
    check_sweep_folder,
    load_cells,
    open_sweep_folder,
    save_cell,
)
from vform_eval.sweep_report import summarise, write_outputs
from vform_model.validation import is_int

__all__ = ["BACKENDS", "MAX_CELLS", "SweepOutcome", "SweepSettings", "sweep"]



@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`sweep` did.

    Attributes:
        result: The content of ``sweep.json``.
        reused: Episodes loaded from the folder instead of run.
        ran: Episodes run now.
        out: The sweep folder (absolute).
    """

    result: dict
    reused: int
    ran: int
    out: Path


MAX_CELLS = 10_000
"""The most grid cells one sweep takes (each builds an env when the sweep is checked)."""


def _check_grid(grid: Mapping, fixed: Mapping, max_steps: int | None) -> dict[str, list]:
    if not grid:
        raise ValueError("the grid is empty: give at least one parameter to sweep")
    names = vform_env.EnvConfig.field_names()
    checked = {}
    for key, values in grid.items():
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"grid: {key!r} is not an env option{hint}; sweep vform_env.EnvConfig fields"
            )
        values = list(values)
        if not values:
            raise ValueError(f"grid {key}: no values")
        seen = set()
        for value in values:
            try:
                text = canonical(value)
            except (TypeError, ValueError):
                raise ValueError(f"grid {key}: {value!r} is not a plain value") from None
            if text in seen:
                raise ValueError(f"grid {key}: the value {value!r} is given twice")
            seen.add(text)
        if key in fixed:
            raise ValueError(f"{key} is both swept (grid) and fixed (an env override)")
        if key == "max_steps" and max_steps is not None:
            raise ValueError("max_steps is both swept (grid) and fixed (the episode cap)")
        if key == "length_scale":
            raise ValueError(
                "grid: length_scale scales the DMPC and the planning of the whole sweep; "
                "give it as a fixed option (--scale S) and run one sweep per value"
            )
        checked[key] = values
    cells = math.prod(len(v) for v in checked.values())
    if cells > MAX_CELLS:
        shape = " x ".join(str(len(v)) for v in checked.values())
        raise ValueError(
            f"the grid has {shape} = {cells:,} cells, more than MAX_CELLS ({MAX_CELLS:,}): "
            "every cell's env is built and checked before the first episode"
        )
    return checked


def _check_inputs(policies, seeds) -> tuple[list[PolicySpec], list[int]]:
    specs = [PolicySpec.parse(p) for p in policies]
    texts = [spec.text for spec in specs]
    if not texts:
        raise ValueError("give at least one policy")
    if len(set(texts)) != len(texts):
        raise ValueError(f"policy listed twice in {texts}")
    seeds = list(seeds)
    if not seeds:
        raise ValueError("give at least one seed")
    for seed in seeds:
        if not is_int(seed) or seed < 0:
            raise ValueError(f"seeds must be ints >= 0, got {seed!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seed listed twice in {seeds}")
    return specs, [int(s) for s in seeds]


def _check_saved(settings: SweepSettings, saved, cache: dict, out: Path) -> None:
    """Refuses saved episodes of other settings, or of a scenario that builds otherwise."""
    advice = f"use another --out than {out}, or --overwrite to replace what vform sweep wrote"
    for path, payload in saved:
        expected = settings.recorded(PolicySpec.parse(payload["policy"]).uses_dmpc)
        there = payload["settings"]
        if there != expected:
            keys = sorted(set(expected) | set(there if isinstance(there, dict) else {}))
            differ = [
                k for k in keys if not isinstance(there, dict) or there.get(k) != expected.get(k)
            ]
            shown = "; ".join(
                f"{k}: {json.dumps(expected.get(k))} now, "
                f"{json.dumps(there.get(k) if isinstance(there, dict) else None)} there"
                for k in differ[:2]
            )
            raise ValueError(
                f"{path.name} in {out} was run with other settings ({shown}); {advice}"
            )
        seed, cell = payload["seed"], payload["cell"]
        now = settings.build(seed, settings.options(cell), cache).content_hash()
        if payload["row"].get("content_hash") != now:
            cause = "the map or its planning" if settings.map else "the scenario code"
            raise ValueError(
                f"{path.name} in {out} was run on scenario {settings.scenario}/{seed} with content "
                f"hash {str(payload['row'].get('content_hash'))[:12]}, which now builds to "
                f"{now[:12]} ({cause} changed); {advice}"
            )


def _in_process(jobs: Sequence[Job], settings, factory) -> Iterator[tuple[int, dict]]:
    for i, (policy, cell, seed) in enumerate(jobs):
        yield i, run_cell(settings, policy, cell, seed, factory=factory)


def _ray_runner():
    try:
        from vform_eval.sweep_ray import run_episodes  # Ray: the rllib extra

        return run_episodes
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise ValueError("backend 'ray' needs Ray: pip install 'vform[rllib]'") from None


def sweep(
    out: str | Path,
    grid: Mapping[str, Sequence],
    policies: Sequence[str | Callable] = ("dmpc",),
    scenario: str = "paper",
    seeds: Sequence[int] = (0,),
    map_task: MapTask | None = None,
    log: Callable[[str], None] | None = None,
    settings: RunSettings | None = None,
    **options: Any,
) -> SweepOutcome:
    """Runs every policy on every cell of ``grid`` with every seed, resumably, into ``out``.

    Args:
        out: The sweep folder: created if missing; an existing one must be empty or one
            vform sweep wrote (:func:`vform_eval.sweep_folder.sweep_refusal`).
        grid: EnvConfig field -> the values to try (the cells: their cartesian product).
        policies: Policy specs (:class:`vform_eval.policies.PolicySpec`) or classes /
            factories of your own (:mod:`vform_model.policy`), as ``compare`` takes them.
        scenario: A registered scenario, built per seed (ignored with ``map_task``).
        seeds: Scenario build and reset seeds.
        map_task: A user map to plan each episode's scenario on (per seed, V and length
            scale) instead of ``scenario``; recorded with its file and grid hash, so that a
            rerun on a changed map is refused.
        log: Where the one-line notes go (episodes reused; an interruption).
        settings: How the episodes run (:class:`vform_eval.run_settings.RunSettings`, as
            ``compare`` takes it): the cap, the fixed (not gridded) env overrides, the
            DMPC's solver and options, saved models' checks, the backend, progress, plots,
            ``overwrite`` (clear what vform sweep wrote in ``out`` first, by a swap, and run
            all) and the command recorded in ``sweep.json`` and ``sweep.md``.
        **options: The same settings as keywords, instead of ``settings``.

    Everything is checked before the first episode: the grid (every cell is a valid
    EnvConfig and builds an env), the policies against every cell's env, the folder, and
    every saved episode against these settings.

    Raises:
        ValueError: A bad grid, seed, policy, option or backend; a refused folder
            (``OutputFolderError``); saved episodes of other settings or scenario hashes.
    """
    run = RunSettings.of(settings, options)
    max_steps, solver, overwrite = run.max_steps, run.solver, run.overwrite
    allow_mismatch, trust_pickle = run.allow_mismatch, run.trust_pickle
    log = log or (lambda _text: None)
    specs, seeds = _check_inputs(policies, seeds)
    fixed = dict(run.overrides)
    if "max_steps" in fixed:
        if max_steps is not None:
            raise ValueError("max_steps is given twice (the cap and an env override)")
        max_steps = fixed.pop("max_steps")
    grid = _check_grid(grid, fixed, max_steps)
    if map_task is not None:
        scenario = map_task.name
    elif scenario not in scenarios.names():
        raise ValueError(
            f"unknown scenario {scenario!r}; registered: {', '.join(scenarios.names())}"
        )
    # The DMPC at the env's length scale (one per sweep: the controller is not rebuilt per cell).
    dmpc = scaled_dmpc(dict(run.dmpc), fixed)
    shared = SweepSettings(scenario, fixed, max_steps, solver, dmpc, tuple(grid), map_task)
    dmpc_config(solver, shared.dmpc)  # a bad DMPC option fails here
    try:
        vform_env.EnvConfig.from_overrides(shared.options({}))
    except ValueError as exc:
        raise ValueError(f"env option: {exc}") from None
    cells = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
    for cell in cells:
        try:
            vform_env.EnvConfig.from_overrides(shared.options(cell))
        except ValueError as exc:
            raise ValueError(f"grid cell {cell_label(cell)}: {exc}") from None
    out = check_sweep_folder(out, overwrite)
    cache: dict = {}
    envs = []
    try:
        for cell in cells:
            try:
                envs.append(episode_env(shared, cell, seeds[0], cache))
            except ValueError as exc:
                raise ValueError(f"grid cell {cell_label(cell)}: {exc}") from None
        factory = PolicyFactory(specs, envs, solver, shared.dmpc, allow_mismatch, trust_pickle)
        for cell, env in zip(cells, envs, strict=True):
            for spec in specs:
                try:
                    factory.make(spec, env, seeds[0])
                except ValueError as exc:
                    raise ValueError(f"grid cell {cell_label(cell)}, {spec.text}: {exc}") from None
    finally:
        for env in envs:
            env.close()
    saved = [] if overwrite else load_cells(out)
    _check_saved(shared, saved, cache, out)
    done = {path.name for path, _ in saved}
    wanted = [(spec.text, cell, seed) for cell in cells for seed in seeds for spec in specs]
    jobs = [job for job in wanted if cell_file_name(*job) not in done]
    reused = len(wanted) - len(jobs)
    log(f"{reused} of {len(wanted)} episodes already in {out} (reused), {len(jobs)} to run")
    open_sweep_folder(out, overwrite)
    if run.backend == "ray":
        runner = _ray_runner()(
            jobs,
            shared,
            allow_mismatch=allow_mismatch,
            trust_pickle=trust_pickle,
            address=run.address,
        )
    else:
        runner = _in_process(jobs, shared, factory)
    ran = 0
    bar = tqdm(total=len(jobs), disable=not run.progress, unit="ep")
    try:
        with contextlib.closing(runner):
            for _i, payload in runner:
                save_cell(out, payload)
                ran += 1
                bar.set_description(f"{payload['policy']} {cell_label(payload['cell'])}")
                bar.update(1)
    except KeyboardInterrupt:
        bar.close()
        log(
            f"interrupted: {reused + ran} of {len(wanted)} episodes saved in {out}; "
            "run the same command again to resume"
        )
        raise
    bar.close()
    everything = load_cells(out)
    _check_saved(shared, everything, cache, out)
    result = summarise(
        shared,
        [payload for _, payload in everything],
        policies=[spec.text for spec in specs],
        grid=grid,
        seeds=seeds,
        command=run.command,
        backend=run.backend,
    )
    write_outputs(out, result, run.plots)
    return SweepOutcome(result, reused, ran, out)
