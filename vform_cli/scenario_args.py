"""Where an episode flies, as every command takes it: ``--scenario NAME`` or ``--map FILE
--start X,Y --goal X,Y [--clearance D] [--goal-heading DEG]``, and ``--scale S``.

``vform run``, ``plan``, ``compare``, ``sweep`` and ``train`` add these flags with
:func:`add_scenario_args`, check them with :func:`check_scenario_args` before any work, and
build the scenario with :func:`map_task` and :func:`build_scenario`, so a map is read and
planned the same way everywhere.

``--scale S`` (the env option ``length_scale``, :func:`apply_scale`) adapts the paper's
setup to robots ``S`` times the paper's size: every length and speed default of the env,
the DMPC (:func:`vform_eval.map_task.scaled_dmpc`), the planning clearance of a map
(``3 S``) and the V's spacing (``2 S``, :func:`vform_eval.map_task.formation_for`) are
multiplied by ``S``; explicit ``--set`` / ``--dmpc`` / ``--clearance`` values win.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from pathlib import Path

from vform_cli.errors import UsageError
from vform_env import scenarios
from vform_env.scenario import Scenario
from vform_eval.map_task import MapTask, formation_for

__all__ = [
    "MAX_SCALE",
    "MIN_SCALE",
    "add_scale",
    "add_scenario_args",
    "apply_scale",
    "build_scenario",
    "check_scenario_args",
    "clearance",
    "heading",
    "map_task",
    "point",
    "scale",
]

MIN_SCALE = 1e-6
MAX_SCALE = 1e6
"""The range of ``--scale`` (``vform_env.EnvConfig.length_scale``'s)."""


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what} (finite), got {text!r}")
    return value


def point(text: str) -> tuple[float, float]:
    """``X,Y``: a position [map units], two finite numbers."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y (two numbers), got {text!r}")
    x, y = (_number(part, "X,Y (two numbers)") for part in parts)
    return x, y


def clearance(text: str) -> float:
    """``--clearance``: a distance > 0 [map units]."""
    value = _number(text, "a distance > 0 [map units]")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a distance > 0 [map units], got {text!r}")
    return value


def heading(text: str) -> float:
    """``--goal-heading``: a direction [deg], counter-clockwise from +x."""
    return _number(text, "a heading in degrees")


def scale(text: str) -> float:
    """``--scale``: a length scale in ``[MIN_SCALE, MAX_SCALE]``."""
    value = _number(text, "a length scale (a number > 0)")
    if not MIN_SCALE <= value <= MAX_SCALE:
        raise argparse.ArgumentTypeError(
            f"expected a length scale in [{MIN_SCALE:g}, {MAX_SCALE:g}], got {text!r}"
        )
    return value


def add_scale(parser: argparse.ArgumentParser) -> None:
    """``--scale S`` into ``args.scale`` (``None`` when not given)."""
    parser.add_argument(
        "--scale",
        type=scale,
        default=None,
        metavar="S",
        help="length scale: every length and speed default (robot radius 0.3, V spacing 2, "
        "barriers 2.5/4, sensing 3, v_max 1, planning clearance 3, ...) times S; pick S = "
        "robot radius / 0.3 in map units (the env option length_scale)",
    )


def add_scenario_args(parser: argparse.ArgumentParser, scenario: bool = True) -> None:
    """``--scenario`` (unless ``scenario`` is False: ``compare`` has ``--suite``), the map
    flags and ``--scale``."""
    if scenario:
        parser.add_argument(
            "--scenario",
            default=None,
            help="default paper; one of " + ", ".join(scenarios.names()),
        )
    parser.add_argument(
        "--map",
        type=Path,
        default=None,
        metavar="FILE",
        help="your own map (.npy, .png, .pgm, ROS map_server .yaml) instead of a scenario",
    )
    parser.add_argument(
        "--start", type=point, default=None, metavar="X,Y", help="leader start (--map)"
    )
    parser.add_argument(
        "--goal", type=point, default=None, metavar="X,Y", help="leader goal (--map)"
    )
    parser.add_argument(
        "--clearance",
        type=clearance,
        default=None,
        metavar="D",
        help="distance the planned path keeps from obstacles [map units] (--map; default 3 S)",
    )
    parser.add_argument(
        "--goal-heading",
        type=heading,
        default=None,
        metavar="DEG",
        help="direction the V faces at the goal [deg, from +x] (--map; default: the path's)",
    )
    add_scale(parser)


def check_scenario_args(args: argparse.Namespace, source: str = "--scenario") -> None:
    """The combinations of the flags, before any work: ``--map`` with ``--start`` and
    ``--goal``; ``source`` (``--scenario`` or ``--suite``) not with ``--map``; the map's
    planning flags only with ``--map``. One-line :class:`UsageError` each."""
    named = getattr(args, source.lstrip("-"), None)
    if args.map is not None:
        if named is not None:
            raise UsageError(f"give either {source} or --map, not both")
        if args.start is None or args.goal is None:
            raise UsageError("--map needs --start X,Y and --goal X,Y")
        return
    given = [
        flag
        for flag, value in (
            ("--start", args.start),
            ("--goal", args.goal),
            ("--clearance", args.clearance),
            ("--goal-heading", args.goal_heading),
        )
        if value is not None
    ]
    if given:
        verb = "goes" if len(given) == 1 else "go"
        raise UsageError(
            f"{'/'.join(given)} {verb} with --map FILE (a scenario plans its own path)"
        )


def apply_scale(args: argparse.Namespace, options: dict) -> float | None:
    """Puts ``--scale`` into the env ``options`` as ``length_scale`` (given once: a flag
    or ``--set``); returns the length scale in effect, ``None`` for the scenario's own."""
    if args.scale is not None:
        if "length_scale" in options:
            raise UsageError("length_scale is given twice (--scale and --set)")
        options["length_scale"] = args.scale
    return options.get("length_scale")


def map_task(args: argparse.Namespace) -> MapTask | None:
    """The ``--map`` task (the file loaded once: a bad file fails here), or ``None``."""
    if args.map is None:
        return None
    return MapTask.load(args.map, args.start, args.goal, args.clearance, args.goal_heading)


def build_scenario(
    args: argparse.Namespace, seed: int, options: Mapping, task: MapTask | None = None
) -> Scenario:
    """The scenario of ``args`` for ``seed``, built for the V the env ``options`` fly:
    ``task`` (``--map``, planned at the options' length scale) or ``--scenario``."""
    formation = formation_for(options)
    if task is not None:
        length_scale = options.get("length_scale")
        return task.build(seed, formation, 1.0 if length_scale is None else length_scale)
    return scenarios.get_scenario(getattr(args, "scenario", None) or "paper", seed, formation)
