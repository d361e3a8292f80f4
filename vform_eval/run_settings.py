"""How a comparison or a sweep runs its episodes: the settings :func:`vform_eval.compare.
compare` and :func:`vform_eval.sweep.sweep` share, in one frozen dataclass checked once at
construction (a typo in a name, a bad backend or cap fails there, before any work).

Both functions take a :class:`RunSettings` as ``settings=``, or its fields as keywords
(``compare("smoke", ["dmpc"], max_steps=50)``), never both.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any

from vform_model.validation import check_keys, is_int, require

__all__ = ["BACKENDS", "RunSettings"]

BACKENDS = ("inproc", "ray")
"""Where episodes run: in this process, or as Ray tasks (the rllib extra; the same rows)."""


def _frozen(value: Mapping | None, name: str) -> Mapping:
    if value is None:
        return MappingProxyType({})
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a mapping of option names to values, got {value!r}")
    return MappingProxyType(dict(value))


@dataclass(frozen=True)
class RunSettings:
    """What every episode of a comparison or a sweep runs under, and how they run.

    Attributes:
        max_steps: Cap on every episode's length [control steps]; ``None``: each scenario's.
        overrides: :class:`vform_env.EnvConfig` options of every episode.
        solver: The DMPC backend (``DMPCConfig.solver``).
        dmpc: Other :class:`controllers.DMPCConfig` fields for the DMPC; its
            ``length_scale`` is the overrides' unless given here.
        allow_mismatch: Let saved models drive envs built with other env options than
            their ``train.json`` records (a warning lists the differences).
        trust_pickle: Let saved models' pickles be unpickled where vform cannot read them
            as data (``--trust-pickle``; they run code when loaded).
        backend: ``"inproc"`` or ``"ray"`` (:data:`BACKENDS`).
        address: With ``"ray"``: a cluster to join (``"auto"`` or ``HOST:PORT``); ``None``
            starts Ray here (or uses the one this process already started).
        progress: Show a progress bar.
        plots: Write the figures.
        overwrite: Replace (a comparison) or clear (a sweep) what vform wrote in the output
            folder first, by a swap.
        command: The command line, recorded in the outputs.
    """

    max_steps: int | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    solver: str = "sqp"
    dmpc: Mapping[str, Any] = field(default_factory=dict)
    allow_mismatch: bool = False
    trust_pickle: bool = False
    backend: str = "inproc"
    address: str | None = None
    progress: bool = False
    plots: bool = True
    overwrite: bool = False
    command: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "overrides", _frozen(self.overrides, "overrides"))
        object.__setattr__(self, "dmpc", _frozen(self.dmpc, "dmpc"))
        steps = self.max_steps
        require("max_steps", steps is None or (is_int(steps) and steps >= 1), "None or >= 1", steps)
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}; choose from {', '.join(BACKENDS)}")
        if self.address is not None and self.backend != "ray":
            raise ValueError("address names a Ray cluster: it needs backend='ray'")
        for name in ("allow_mismatch", "trust_pickle", "progress", "plots", "overwrite"):
            require(
                name, isinstance(getattr(self, name), bool), "True or False", getattr(self, name)
            )

    @classmethod
    def of(cls, settings: RunSettings | None, options: Mapping[str, Any]) -> RunSettings:
        """``settings``, or one built from ``options`` (its fields by name; an unknown name
        is refused with the one meant)."""
        if settings is not None:
            if options:
                raise ValueError(
                    f"give the run settings as settings= or as keywords, not both "
                    f"(got settings and {', '.join(sorted(options))})"
                )
            if not isinstance(settings, RunSettings):
                raise ValueError(f"settings must be a RunSettings, got {type(settings).__name__}")
            return settings
        check_keys("run setting", [f.name for f in fields(cls)], options)
        return cls(**options)
