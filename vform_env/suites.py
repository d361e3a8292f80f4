"""Frozen evaluation suites: lists of (scenario, seed) with the content hash of each build.

Every policy is evaluated on the entries of a suite, so a comparison is always made on
identical tasks; :func:`build` rebuilds an entry's scenario and refuses to go on when its
hash differs from the frozen one (the scenario code changed). After an intended change,
``python -m vform_env.suites`` prints the new hashes for ``data/suites.json``.

* ``smoke`` — four short episodes (150 steps) for tests;
* ``standard`` — every family, three seeds each, and the ``warehouse`` (one seed), whole
  episodes;
* ``hard`` — the paper's future work as conditions, three seeds each, whole episodes, hard
  on purpose: people crossing the path on ``paper``, guards patrolling the ``corridor``,
  discs wandering through the ``forest``, ``paper`` over a lossy, delayed channel
  (``comm_loss=0.3, comm_delay=2``), ``paper`` with 10x noise and a sensor bias, ``paper``
  with a first-layer robot stopping dead at 60 s, a 21-robot V on the ``field``, and people
  in the ``warehouse``'s aisles.

An entry may fix env options (``options``: the channel, the faults, failures, the number of
robots); they are part of the task, so a comparison's own env options may add to them but
not change them (:func:`env_options`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from typing import Any

from vform_env.config import EnvConfig
from vform_env.scenario import Scenario
from vform_env.scenarios import get_scenario
from vform_model.formation import FormationSpec

__all__ = [
    "ScenarioChangedError",
    "SuiteEntry",
    "build",
    "entry_options",
    "suite",
    "suite_names",
]

# The env options that choose the V, so the scenario is built for it (``open`` and ``field``
# size their maps to it, and the content hash covers it).
_FORMATION_OPTIONS = ("num_robots", "spacing", "half_angle_deg", "leader_index")


class ScenarioChangedError(RuntimeError):
    """A suite entry's scenario no longer builds to its frozen content hash."""


@dataclass(frozen=True)
class SuiteEntry:
    """One task of a suite.

    Attributes:
        scenario: Registry name.
        seed: Seed of the scenario build and of the episode's ``reset``.
        content_hash: Frozen :meth:`Scenario.content_hash` of the build.
        max_steps: Episode length override, ``None`` for the scenario's own.
        options: Env options the entry fixes, as ``(name, value)`` pairs (``env_options``
            gives them as a dict); checked as an :class:`EnvConfig` when loaded.
        name: What the entry is called where one scenario appears under several conditions
            (``paper-comm``); ``None``: the scenario's name.
    """

    scenario: str
    seed: int
    content_hash: str
    max_steps: int | None = None
    options: tuple[tuple[str, Any], ...] = ()
    name: str | None = None

    def __post_init__(self) -> None:
        pairs = self.options.items() if isinstance(self.options, dict) else self.options
        frozen = tuple((str(k), tuple(v) if isinstance(v, list) else v) for k, v in sorted(pairs))
        object.__setattr__(self, "options", frozen)
        EnvConfig.from_overrides(dict(frozen))  # a bad option fails at load, not mid-suite

    @property
    def fixed_options(self) -> dict[str, Any]:
        """The env options the entry fixes (its task: a channel, failures, ...)."""
        return dict(self.options)

    @property
    def label(self) -> str:
        return f"{self.name or self.scenario}/{self.seed}"

    def as_dict(self) -> dict[str, Any]:
        """The JSON form ``data/suites.json`` and ``comparison.json`` hold."""
        out = {
            "scenario": self.scenario,
            "seed": self.seed,
            "content_hash": self.content_hash,
            "max_steps": self.max_steps,
        }
        if self.options or self.name:
            out["name"] = self.name
            out["options"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.options}
        out["label"] = self.label
        return out


def _load() -> dict[str, list[SuiteEntry]]:
    text = resources.files("vform_env").joinpath("data/suites.json").read_text()
    raw = json.loads(text)
    return {
        name: [SuiteEntry(**{k: v for k, v in entry.items() if k != "label"}) for entry in entries]
        for name, entries in raw.items()
    }


def suite_names() -> list[str]:
    return sorted(_load())


def suite(name: str) -> list[SuiteEntry]:
    """The frozen entries of suite ``name``."""
    suites = _load()
    if name not in suites:
        raise ValueError(f"unknown suite {name!r}; known: {', '.join(sorted(suites))}")
    return suites[name]


def build(entry: SuiteEntry) -> Scenario:
    """The entry's scenario (for the V its options fly), checked against its frozen hash."""
    scenario = _scenario(entry.scenario, entry.seed, entry.fixed_options)
    actual = scenario.content_hash()
    if actual != entry.content_hash:
        raise ScenarioChangedError(
            f"suite entry {entry.label}: scenario hash {actual[:12]} differs from the frozen "
            f"{entry.content_hash[:12]}; the scenario code changed — re-freeze the suite "
            f"(python -m vform_env.suites) only if the change is intended"
        )
    return scenario


def entry_options(entry: SuiteEntry, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The env options an episode on ``entry`` asks for: its own, plus ``overrides``.

    Raises:
        ValueError: An override changes an option the entry fixes (the task itself).
    """
    options = entry.fixed_options
    for key, value in (overrides or {}).items():
        if key in options and options[key] != value:
            raise ValueError(
                f"suite entry {entry.label} fixes {key}={options[key]!r}: an env option of the "
                f"comparison cannot change it (got {value!r})"
            )
    return {**options, **(overrides or {})}


def _scenario(name: str, seed: int, options: dict[str, Any]) -> Scenario:
    spec = {k: options[k] for k in _FORMATION_OPTIONS if options.get(k) is not None}
    return get_scenario(name, seed, FormationSpec(**spec) if spec else None)


# The hard suite's conditions (module docstring), by entry name.
_HARD = {
    "paper-crossing": ("paper-crossing", {}),
    "corridor-patrol": ("corridor-patrol", {}),
    "forest-moving": ("forest-moving", {}),
    "paper-comm": ("paper", {"comm_loss": 0.3, "comm_delay": 2}),
    "paper-faults": (
        "paper",
        {
            "sigma_pos": 0.1,
            "sigma_theta_deg": 1.0,
            "sensor_bias_pos": 0.05,
            "sensor_bias_theta_deg": 1.0,
        },
    ),
    "paper-failure": ("paper", {"failures": ["robot_1@60.0:stop"]}),
    "field-21": ("field", {"num_robots": 21}),
    "warehouse-people": ("warehouse-people", {}),
}

# (scenario, seed, max_steps, options, name)
_LAYOUT = {
    "smoke": [
        (scenario, seed, steps, {}, None)
        for scenario, seed, steps in (
            ("open", 0, 150),
            ("corridor", 0, 150),
            ("forest", 1, 150),
            ("paper", 0, 150),
        )
    ],
    "standard": [
        (family, seed, None, {}, None)
        for family in ("paper", "open", "corridor", "forest", "maze")
        for seed in (0, 1, 2)
    ]
    + [("warehouse", 0, None, {}, None)],
    "hard": [
        (scenario, seed, None, options, name)
        for name, (scenario, options) in _HARD.items()
        for seed in (0, 1, 2)
    ],
}


def _freeze() -> str:
    """The suites' JSON with hashes of the scenarios as they build now."""
    out = {}
    for name, entries in _LAYOUT.items():
        out[name] = []
        for scenario, seed, max_steps, options, label in entries:
            entry = SuiteEntry(
                scenario,
                seed,
                _scenario(scenario, seed, options).content_hash(),
                max_steps,
                tuple(options.items()),
                label if label != scenario else None,
            )
            row = entry.as_dict()
            del row["label"]
            out[name].append(row)
    return json.dumps(out, indent=1)


if __name__ == "__main__":
    print(_freeze())
