"""One episode of a sweep, as both backends run it (:func:`run_cell`), and the settings a
sweep folder's episodes share (:class:`SweepSettings`).

An episode ``(policy, cell, seed)`` flies the scenario built for that seed and for the V
the cell flies (:func:`episode_env`, as ``vform run`` builds it for ``--robots``), with the
fixed env options and the cell's; the policy comes from
:class:`vform_eval.policies.PolicyFactory`, the episode from
:func:`vform_eval.rollout.record_episode` (reset seed = the seed; the random policy seeded
alike), its row from :func:`vform_eval.stats.episode_row` (``vform compare``'s row) plus
the cell's values, its id and the scenario's content hash.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field

import vform_env
from vform_env import scenarios
from vform_env.suites import SuiteEntry
from vform_eval.policies import PolicyFactory, PolicySpec, dmpc_config
from vform_eval.rollout import record_episode
from vform_eval.stats import episode_row
from vform_eval.sweep_folder import CELL_FORMAT, cell_id
from vform_model.formation import FormationSpec

__all__ = ["Job", "SweepSettings", "episode_env", "formation_of", "run_cell"]

_FORMATION_FIELDS = tuple(f.name for f in dataclasses.fields(FormationSpec))
Job = tuple[str, dict, int]
"""An episode to run: the policy spec, the cell, the seed."""


@dataclass(frozen=True)
class SweepSettings:
    """What every episode of a sweep folder shares: a saved episode is reused only under
    the same settings (:meth:`recorded`), never mixed with episodes run under others.

    Attributes:
        scenario: Registry name (:func:`vform_env.scenarios.names`); each episode builds it
            with its seed, for the V the episode flies.
        fixed: :class:`vform_env.EnvConfig` options of every episode that are not gridded
            (``--set``, ``--robots``); the cap apart.
        max_steps: Cap on every episode's length [control steps]; ``None``: the scenario's
            own (or a gridded ``max_steps``).
        solver: The DMPC backend (``DMPCConfig.solver``).
        dmpc: The :class:`controllers.DMPCConfig` fields given (``--dmpc``), as the config
            holds them.
        grid_keys: The gridded EnvConfig fields, in the grid's order.
    """

    scenario: str
    fixed: Mapping = field(default_factory=dict)
    max_steps: int | None = None
    solver: str = "sqp"
    dmpc: Mapping = field(default_factory=dict)
    grid_keys: tuple[str, ...] = ()

    def options(self, cell: Mapping) -> dict:
        """The env options of an episode in ``cell``: the fixed ones, the cell's, the cap."""
        options = {**self.fixed, **cell}
        if self.max_steps is not None:
            options["max_steps"] = self.max_steps
        return options

    def recorded(self, kind: str) -> dict:
        """What a cell file of a policy of ``kind`` records, as JSON reads it back: the
        whole DMPC config for the DMPC (a changed default shows too), none for others."""
        dmpc = dmpc_config(self.solver, self.dmpc).to_dict() if kind == "dmpc" else None
        record = {
            "scenario": self.scenario,
            "fixed": dict(self.fixed),
            "max_steps": self.max_steps,
            "grid_keys": sorted(self.grid_keys),
            "dmpc": dmpc,
        }
        return json.loads(json.dumps(record, allow_nan=False))


def formation_of(options: Mapping) -> FormationSpec:
    """The V an episode flies (the scenario is built for it, as ``vform run`` builds it)."""
    return FormationSpec(**{k: options[k] for k in _FORMATION_FIELDS if options.get(k) is not None})


def episode_env(settings: SweepSettings, cell: Mapping, seed: int, cache: dict | None = None):
    """The env of the episode ``(cell, seed)``: ``parallel_env(get_scenario(scenario, seed,
    formation), **options)``; ``cache`` keeps scenarios by (seed, formation)."""
    options = settings.options(cell)
    formation = formation_of(options)
    key = (seed, formation)
    if cache is None or key not in cache:
        scenario = scenarios.get_scenario(settings.scenario, seed, formation)
        if cache is None:
            return vform_env.parallel_env(scenario, **options)
        cache[key] = scenario
    return vform_env.parallel_env(cache[key], **options)


def run_cell(
    settings: SweepSettings,
    policy: str,
    cell: Mapping,
    seed: int,
    factory: PolicyFactory | None = None,
    allow_mismatch: bool = False,
) -> dict:
    """One episode, as the content of its cell file (what both backends run): the policy,
    the cell, its id, the seed, the settings it ran under and its row. ``factory``: the
    driver's (else one is built for this env)."""
    spec = PolicySpec.parse(policy)
    env = episode_env(settings, cell, seed)
    try:
        if factory is None:
            factory = PolicyFactory([spec], [env], settings.solver, settings.dmpc, allow_mismatch)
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
                "settings": settings.recorded(spec.kind),
                "row": row,
            },
            allow_nan=False,
        )
    )
