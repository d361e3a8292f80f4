"""One episode of a sweep, as both backends run it (:func:`run_cell`), and the settings a
sweep folder's episodes share (:class:`SweepSettings`).

An episode ``(policy, cell, seed)`` flies the scenario built for that seed and for the V
the cell flies (:func:`episode_env`, as ``vform run`` builds it for ``--robots``; on a
user map, :class:`vform_eval.map_task.MapTask`, planned for them), with the
fixed env options and the cell's; the policy comes from
:class:`vform_eval.policies.PolicyFactory`, the episode from
:func:`vform_eval.rollout.record_episode` (reset seed = the seed; the random policy seeded
alike), its row from :func:`vform_eval.stats.episode_row` (``vform compare``'s row) plus
the cell's values, its id and the scenario's content hash.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field

import vform_env
from vform_env import scenarios
from vform_env.scenario import Scenario
from vform_env.suites import SuiteEntry
from vform_eval.map_task import MapTask, formation_for
from vform_eval.policies import PolicyFactory, PolicySpec, dmpc_config
from vform_eval.rollout import record_episode
from vform_eval.stats import episode_row
from vform_eval.sweep_folder import CELL_FORMAT, cell_id

__all__ = ["Job", "SweepSettings", "episode_env", "run_cell"]

Job = tuple[str, dict, int]
"""An episode to run: the policy spec, the cell, the seed."""


@dataclass(frozen=True)
class SweepSettings:
    """What every episode of a sweep folder shares: a saved episode is reused only under
    the same settings (:meth:`recorded`), never mixed with episodes run under others.

    Attributes:
        scenario: Registry name (:func:`vform_env.scenarios.names`); each episode builds it
            with its seed, for the V the episode flies. With ``map``: the map's name.
        fixed: :class:`vform_env.EnvConfig` options of every episode that are not gridded
            (``--set``, ``--robots``, ``--scale``); the cap apart.
        max_steps: Cap on every episode's length [control steps]; ``None``: the scenario's
            own (or a gridded ``max_steps``).
        solver: The DMPC backend (``DMPCConfig.solver``).
        dmpc: The :class:`controllers.DMPCConfig` fields given (``--dmpc``, ``--scale``'s
            ``length_scale``), as the config holds them.
        grid_keys: The gridded EnvConfig fields, in the grid's order.
        map: A user map (``--map``) each episode plans its scenario on, for its seed, V and
            length scale, instead of the registry's ``scenario``; ``None``: the registry's.
    """

    scenario: str
    fixed: Mapping = field(default_factory=dict)
    max_steps: int | None = None
    solver: str = "sqp"
    dmpc: Mapping = field(default_factory=dict)
    grid_keys: tuple[str, ...] = ()
    map: MapTask | None = None

    def options(self, cell: Mapping) -> dict:
        """The env options of an episode in ``cell``: the fixed ones, the cell's, the cap."""
        options = {**self.fixed, **cell}
        if self.max_steps is not None:
            options["max_steps"] = self.max_steps
        return options

    def recorded(self, uses_dmpc: bool) -> dict:
        """What a cell file of a policy records, as JSON reads it back: the whole DMPC config
        for one that runs it (an MPC architecture or a shield: ``PolicySpec.uses_dmpc``; a
        changed default shows too), none for others; the
        map task (its file and grid hash) on a user map only, so that folders written
        before maps keep their settings."""
        dmpc = dmpc_config(self.solver, self.dmpc).to_dict() if uses_dmpc else None
        record = {
            "scenario": self.scenario,
            "fixed": dict(self.fixed),
            "max_steps": self.max_steps,
            "grid_keys": sorted(self.grid_keys),
            "dmpc": dmpc,
        }
        if self.map is not None:
            record["map"] = self.map.as_dict()
        return json.loads(json.dumps(record, allow_nan=False))

    def build(self, seed: int, options: Mapping, cache: dict | None = None) -> Scenario:
        """The scenario of an episode under env ``options`` with ``seed``: the registry's
        (or the map's, planned at the options' length scale) for the V the options fly;
        ``cache`` keeps them by (seed, V, length scale)."""
        formation = formation_for(options)
        scale = options.get("length_scale")
        key = (seed, formation, scale)
        if cache is not None and key in cache:
            return cache[key]
        if self.map is not None:
            scenario = self.map.build(seed, formation, 1.0 if scale is None else scale)
        else:
            scenario = scenarios.get_scenario(self.scenario, seed, formation)
        if cache is not None:
            cache[key] = scenario
        return scenario


def episode_env(settings: SweepSettings, cell: Mapping, seed: int, cache: dict | None = None):
    """The env of the episode ``(cell, seed)``: ``parallel_env(scenario, **options)``,
    the scenario built by :meth:`SweepSettings.build` (``cache``: its cache)."""
    options = settings.options(cell)
    return vform_env.parallel_env(settings.build(seed, options, cache), **options)


def run_cell(
    settings: SweepSettings,
    policy: str,
    cell: Mapping,
    seed: int,
    factory: PolicyFactory | None = None,
    allow_mismatch: bool = False,
    trust_pickle: bool = False,
) -> dict:
    """One episode, as the content of its cell file (what both backends run): the policy,
    the cell, its id, the seed, the settings it ran under and its row. ``factory``: the
    driver's (else one is built for this env, with ``allow_mismatch`` and ``trust_pickle``)."""
    spec = PolicySpec.parse(policy)
    env = episode_env(settings, cell, seed)
    try:
        if factory is None:
            factory = PolicyFactory(
                [spec], [env], settings.solver, settings.dmpc, allow_mismatch, trust_pickle
            )
        record = record_episode(env, factory.make(spec, env, seed), seed=seed)
    finally:
        env.close()
    content_hash = record.meta["content_hash"]
    cap = settings.options(cell).get("max_steps")
    row = episode_row(record, spec.text, SuiteEntry(settings.scenario, seed, content_hash, cap), 0)
    row.update(cell=dict(cell), cell_id=cell_id(cell), content_hash=content_hash)
    return json.loads(
        json.dumps(
            {
                "vform_sweep_cell": CELL_FORMAT,
                "policy": spec.text,
                "cell": dict(cell),
                "cell_id": cell_id(cell),
                "seed": int(seed),
                "settings": settings.recorded(spec.uses_dmpc),
                "row": row,
            },
            allow_nan=False,
        )
    )
