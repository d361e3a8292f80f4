"""Frozen evaluation suites: lists of (scenario, seed) with the content hash of each build.

Every policy is evaluated on the entries of a suite, so a comparison is always made on
identical tasks; :func:`build` rebuilds an entry's scenario and refuses to go on when its
hash differs from the frozen one (the scenario code changed). After an intended change,
``python -m vform_env.suites`` prints the new hashes for ``data/suites.json``.

* ``smoke`` — four short episodes (150 steps) for tests;
* ``standard`` — every family, three seeds each, whole episodes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources

from vform_env.scenario import Scenario
from vform_env.scenarios import get_scenario

__all__ = ["ScenarioChangedError", "SuiteEntry", "build", "suite", "suite_names"]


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
    """

    scenario: str
    seed: int
    content_hash: str
    max_steps: int | None = None

    @property
    def label(self) -> str:
        return f"{self.scenario}/{self.seed}"


def _load() -> dict[str, list[SuiteEntry]]:
    text = resources.files("vform_env").joinpath("data/suites.json").read_text()
    raw = json.loads(text)
    return {name: [SuiteEntry(**entry) for entry in entries] for name, entries in raw.items()}


def suite_names() -> list[str]:
    return sorted(_load())


def suite(name: str) -> list[SuiteEntry]:
    """The frozen entries of suite ``name``."""
    suites = _load()
    if name not in suites:
        raise ValueError(f"unknown suite {name!r}; known: {', '.join(sorted(suites))}")
    return suites[name]


def build(entry: SuiteEntry) -> Scenario:
    """The entry's scenario, checked against its frozen hash."""
    scenario = get_scenario(entry.scenario, entry.seed)
    actual = scenario.content_hash()
    if actual != entry.content_hash:
        raise ScenarioChangedError(
            f"suite entry {entry.label}: scenario hash {actual[:12]} differs from the frozen "
            f"{entry.content_hash[:12]}; the scenario code changed — re-freeze the suite "
            f"(python -m vform_env.suites) only if the change is intended"
        )
    return scenario


_LAYOUT = {
    "smoke": [("open", 0, 150), ("corridor", 0, 150), ("forest", 1, 150), ("paper", 0, 150)],
    "standard": [
        (family, seed, None)
        for family in ("paper", "open", "corridor", "forest", "maze")
        for seed in (0, 1, 2)
    ],
}


def _freeze() -> str:
    """The suites' JSON with hashes of the scenarios as they build now."""
    out = {}
    for name, entries in _LAYOUT.items():
        out[name] = [
            {
                "scenario": scenario,
                "seed": seed,
                "content_hash": get_scenario(scenario, seed).content_hash(),
                "max_steps": max_steps,
            }
            for scenario, seed, max_steps in entries
        ]
    return json.dumps(out, indent=1)


if __name__ == "__main__":
    print(_freeze())
