"""What every benchmark shares: the ``--quick`` presets, the machine record and the JSON line.

Not a benchmark itself (``make bench`` skips files starting with ``_``). The scripts import
it as a sibling module: Python puts a script's own folder first on ``sys.path``, so this
needs no path manipulation, and everything else they import is the installed project.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

__all__ = ["emit", "machine_info", "parse_args", "require_at_least"]


def parse_args(
    parser: argparse.ArgumentParser, quick: dict[str, Any], argv: list[str] | None = None
) -> argparse.Namespace:
    """``parser``'s arguments plus ``--quick``, which swaps in the ``quick`` defaults.

    Flags given explicitly still win over the quick presets, so ``--quick --steps 50`` works.
    """
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes and few repetitions (seconds; CI)"
    )
    known, _ = parser.parse_known_args(argv)
    if known.quick:
        parser.set_defaults(**quick)
    return parser.parse_args(argv)


def require_at_least(
    parser: argparse.ArgumentParser, args: argparse.Namespace, minima: dict[str, float]
) -> None:
    """Exits with status 2 and a one-line error naming the first flag below its minimum.

    ``minima`` maps a flag (``"--train-steps"``) to its least value; a list-valued flag
    (``nargs="+"``) must have every element at least that.
    """
    for flag, least in minima.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if min(value if isinstance(value, list) else [value]) < least:
            parser.error(f"{flag} must be >= {least:g}, got {value}")


def _cpu_model() -> str:
    # platform.processor() is often just "x86_64" on Linux; the model name says more.
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    """The machine a figure was measured on, for the README's provenance."""
    affinity = getattr(os, "sched_getaffinity", None)
    return {
        "processor": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": len(affinity(0)) if affinity else os.cpu_count(),
        "system": platform.system(),
        "python": platform.python_version(),
    }


def emit(figures: dict[str, Any]) -> dict[str, Any]:
    """Prints ``figures`` plus the machine as ONE JSON object: the last line of stdout."""
    record = {**figures, "machine": machine_info()}
    print(json.dumps(record), flush=True)
    return record
