"""A task on a user's map file (``--map FILE --start X,Y --goal X,Y``), as ``vform run``,
``plan``, ``compare`` and ``sweep`` all build it, and the V an episode flies.

:class:`MapTask` holds the map (loaded once, with a content hash of the grid) and the
planning request; :meth:`MapTask.build` plans the scenario for one seed, one V and one
length scale through :func:`vform_env.scenarios.from_grid`. :func:`formation_for` is the V
of a set of env options: the formation fields given, the paper's spacing times the length
scale otherwise, so a scenario is built for the V the env will fly (``open`` sizes its map
to it; a user map plans for it). :class:`MapEntry` is a comparison entry on a map: the
attributes of a :class:`vform_env.suites.SuiteEntry`, with the scenario built instead of a
registry name (``vform compare --map``). :func:`scaled_dmpc` gives the DMPC the env's length
scale, so that ``--scale`` (the env option ``length_scale``) scales the controller too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vform_env import scenarios
from vform_env.gridmap import GridMap
from vform_env.scenario import Scenario
from vform_model.formation import FormationSpec

__all__ = [
    "FORMATION_FIELDS",
    "MapEntry",
    "MapTask",
    "formation_for",
    "grid_hash",
    "scaled_dmpc",
]

FORMATION_FIELDS = tuple(f.name for f in dataclasses.fields(FormationSpec))
"""The env options that shape the V (:class:`vform_model.formation.FormationSpec` fields)."""


def formation_for(options: Mapping[str, Any]) -> FormationSpec:
    """The V flown under the env options ``options``: their formation fields where given,
    the defaults otherwise, with the paper's spacing times ``options["length_scale"]``
    (the env scales it alike: ``vform_env.config``'s *Length scale*)."""
    given = {k: options[k] for k in FORMATION_FIELDS if options.get(k) is not None}
    scale = options.get("length_scale")
    if "spacing" not in given and scale is not None and scale != 1:
        given["spacing"] = FormationSpec().spacing * scale
    return FormationSpec(**given)


def grid_hash(grid: GridMap) -> str:
    """SHA-256 of what a map file defines: the occupancy, its shape, resolution and origin
    (the file's own bytes would miss the image a ROS YAML names)."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(grid.occupancy).tobytes())
    digest.update(repr((grid.occupancy.shape, grid.resolution, grid.origin)).encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class MapTask:
    """A leader's trip on a user's map, planned per seed, V and length scale.

    Attributes:
        file: The map file (``.npy``, picture, ROS ``.yaml``), as an absolute path.
        start: Leader start position [map units].
        goal: Leader goal position [map units].
        clearance: Distance the planned path keeps from obstacles [map units]; ``None``:
            ``vform_env.scenarios.PLANNING_CLEARANCE`` times the length scale.
        goal_heading: Direction the V faces at the goal [deg]; ``None``: the path's own.
        name: The scenario's name (default: the file's stem).
        grid: The map as loaded (:meth:`load`); not compared.
        digest: :func:`grid_hash` of ``grid``: a changed file shows in it.
    """

    file: str
    start: tuple[float, float]
    goal: tuple[float, float]
    clearance: float | None = None
    goal_heading: float | None = None
    name: str = ""
    grid: GridMap | None = field(default=None, compare=False, repr=False)
    digest: str = ""

    @classmethod
    def load(
        cls,
        file: str | os.PathLike,
        start: tuple[float, float],
        goal: tuple[float, float],
        clearance: float | None = None,
        goal_heading: float | None = None,
        name: str | None = None,
    ) -> MapTask:
        """Loads the map file once (a bad file: ``MapFormatError``, naming it)."""
        grid = GridMap.load(file)  # its errors name the file as given
        path = Path(os.path.abspath(file))
        return cls(
            file=str(path),
            start=(float(start[0]), float(start[1])),
            goal=(float(goal[0]), float(goal[1])),
            clearance=None if clearance is None else float(clearance),
            goal_heading=None if goal_heading is None else float(goal_heading),
            name=name or path.stem,
            grid=grid,
            digest=grid_hash(grid),
        )

    def build(
        self, seed: int = 0, formation: FormationSpec | None = None, length_scale: float = 1.0
    ) -> Scenario:
        """The scenario for ``seed``, the V ``formation`` and ``length_scale``
        (:func:`vform_env.scenarios.from_grid`: start or goal in an obstacle, or no path,
        is a one-line ``ValueError``)."""
        return scenarios.from_grid(
            self.grid if self.grid is not None else self.file,
            self.start,
            self.goal,
            name=self.name,
            clearance=self.clearance,
            formation=formation,
            goal_heading=self.goal_heading,
            length_scale=1.0 if length_scale is None else float(length_scale),
            seed=int(seed),
        )

    def as_dict(self) -> dict[str, Any]:
        """What comparison and sweep files record of the task (JSON-safe)."""
        return {
            "file": self.file,
            "grid_sha256": self.digest,
            "start": list(self.start),
            "goal": list(self.goal),
            "clearance": self.clearance,
            "goal_heading": self.goal_heading,
        }


@dataclass(frozen=True)
class MapEntry:
    """A comparison entry on a user map (``vform compare --map``): what
    :class:`vform_env.suites.SuiteEntry` offers, with the scenario built already.

    Attributes:
        task: The map task the scenario was planned from.
        seed: Seed of the scenario build and of the episode's ``reset``.
        built: The scenario (:meth:`MapTask.build` for this seed).
        max_steps: Episode length override, ``None`` for the scenario's own.
    """

    task: MapTask
    seed: int
    built: Scenario
    max_steps: int | None = None
    options: tuple = ()  # a suite entry's fixed env options: a map fixes none
    content_hash: str = field(init=False, default="")

    def __post_init__(self) -> None:
        object.__setattr__(self, "content_hash", self.built.content_hash())

    @property
    def scenario(self) -> str:
        return self.built.name

    @property
    def name(self) -> str:
        return self.built.name

    @property
    def fixed_options(self) -> dict[str, Any]:
        """A map entry fixes no env option."""
        return {}

    @property
    def label(self) -> str:
        return f"{self.built.name}/{self.seed}"

    def as_dict(self) -> dict[str, Any]:
        """The JSON form ``comparison.json`` holds: a suite entry's keys and the map's."""
        return {
            "scenario": self.built.name,
            "seed": self.seed,
            "content_hash": self.content_hash,
            "max_steps": self.max_steps,
            "map": self.task.as_dict(),
            "label": self.label,
        }


def scaled_dmpc(dmpc: Mapping[str, Any] | None, options: Mapping[str, Any]) -> dict[str, Any]:
    """The DMPC fields of episodes under env ``options``: ``dmpc`` with the env's
    ``length_scale`` added (the controller scaled with the env it drives, as
    ``DMPCPolicy.from_env`` does without a config), unless ``dmpc`` names one itself."""
    fields = dict(dmpc or {})
    scale = options.get("length_scale")
    if scale is not None and "length_scale" not in fields:
        fields["length_scale"] = scale
    return fields
