"""Entry point of the ``vform`` command.

Each subcommand lives in its own module and registers itself through ``add_parser``; this
file only wires them together, so that ``vform --help`` lists everything.

Ctrl-C is one line and status 130 at any moment of a command: the subcommands (numpy,
numba, pymunk, matplotlib: a second or two of imports) are imported inside :func:`main`'s
handler rather than at the top of this module, so an interrupt while they load is caught
like one during the work; once the command has finished, the program ignores Ctrl-C while
the interpreter shuts down (its exit status is decided). A Ctrl-C that lands inside one of
pymunk's collision callbacks (Python called from C, where cffi would swallow the
KeyboardInterrupt) is given again 10 ms later (:func:`_interrupt`).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import re
import signal
import sys
import threading
import warnings
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

from vform_cli.errors import UsageError, one_line

__all__ = ["build_parser", "main"]

_SUBCOMMANDS = (
    "run_cmd",
    "report_cmd",
    "plan_cmd",
    "scenarios_cmd",
    "train_cmd",
    "compare_cmd",
    "sweep_cmd",
)


class _DefaultsHelp(argparse.HelpFormatter):
    """Every option's default in its help, unless the help already says it or there is
    none to say (``None``, a flag off, an empty list)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        quiet = default is None or isinstance(default, bool) or default == [] or default == ()
        if "default" in text or quiet or default is argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error style: one line naming the command and the fault,
    exit status 2 (argparse prints its usage block first; ``--help`` still shows it), and
    defaults shown in every ``--help``."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _DefaultsHelp)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def version() -> str:
    """The installed vform's version (``unknown`` when run from a tree never installed)."""
    try:
        return metadata.version("vform")
    except metadata.PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="vform",
        description="Layered virtual-leader DMPC for V formations of omni robots: "
        "scenarios, runs, reports, RL baselines.",
    )
    parser.add_argument("--version", action="version", version=f"vform {version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMANDS:
        importlib.import_module(f"vform_cli.{name}").add_parser(commands)
    return parser


# What a user can cause: bad arguments or files (ValueError covers MapFormatError,
# RunFormatError and OutputFolderError), any failure of the filesystem (OSError: missing
# file, permission denied, read-only or full disk, a file where a folder should be), and a
# suite scenario that changed. Anything else is a bug and keeps its traceback.
# MemoryError: a size the checks let through but this machine cannot hold (a replay buffer of
# 10^13 transitions): the user's to change, so one line too.
# (ScenarioChangedError is added on use: vform_env is one of the imports main() guards.)
_USER_ERRORS = (UsageError, ValueError, OSError, MemoryError)
INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


# A list of numbers that starts with a minus (`--start -5,-15`, a ROS map's origin): argparse
# reads a lone negative number as a value but this as an unknown option.
_NEGATIVE_LIST = re.compile(r"^-\d[\d.eE+-]*(,\s*[+-]?\d[\d.eE+-]*)+$")


def joined_negative_values(argv: Sequence[str]) -> list[str]:
    """``argv`` with ``--flag -5,-15`` written as ``--flag=-5,-15``, so that argparse takes
    a comma-separated list of numbers starting with a minus as the flag's value."""
    out: list[str] = []
    for token in argv:
        last = out[-1] if out else ""
        if _NEGATIVE_LIST.match(token) and last.startswith("--") and "=" not in last:
            out[-1] = f"{last}={token}"
        else:
            out.append(token)
    return out


# pymunk's collision callbacks are Python called from C through cffi, which prints and
# swallows any exception raised in them: a KeyboardInterrupt raised there was lost (the run
# went on) or left the physics half-updated (a crash). A Ctrl-C that arrives there is sent
# again a moment later, when the physics has most likely returned.
_CALLBACKS = os.path.join("pymunk", "_callbacks.py")
_RETRY_S = 0.01


def _inside_c_callback(frame) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.endswith(_CALLBACKS):
            return True
        frame = frame.f_back
    return False


def _interrupt(signum: int, frame) -> None:
    """SIGINT as Python's own handler gives it (KeyboardInterrupt), except inside a physics
    callback, where it is given again :data:`_RETRY_S` later."""
    if _inside_c_callback(frame):
        retry = threading.Timer(_RETRY_S, os.kill, (os.getpid(), signal.SIGINT))
        retry.daemon = True
        retry.start()
        return
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``vform ARGS``; returns the exit status (2: bad input, one line on stderr;
    130: interrupted, one line). ``argv`` ``None``: the program's own arguments, and this
    is the program (Ctrl-C is then ignored on the way out, and never lost in the physics)."""
    command = "vform"
    program = argv is None and threading.current_thread() is threading.main_thread()
    if program and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupt)
    try:
        parser = build_parser()
        args = parser.parse_args(joined_negative_values(sys.argv[1:] if argv is None else argv))
        command = f"vform {args.command}" if args.command else command
        return _run(parser, args)
    except KeyboardInterrupt:
        # The run folder is written under a hidden name and removed on the way out, so an
        # interrupted command leaves nothing that looks finished.
        print(f"\n{command}: interrupted", file=sys.stderr)
        return INTERRUPTED
    finally:
        if program:
            # Atexit handlers (Ray's, tqdm's) must not print a traceback for a late Ctrl-C.
            signal.signal(signal.SIGINT, signal.SIG_IGN)


# The packages whose numba kernels are compiled on first use and cached (cache=True).
_KERNEL_PACKAGES = ("vform_model", "vform_env", "controllers")
# Commands that call no kernel: nothing to compile, nothing to say.
_NO_KERNELS = ("report", "scenarios")


def kernels_cached() -> bool:
    """Whether numba's cache holds vform's compiled kernels (an index file of any of them,
    in ``NUMBA_CACHE_DIR`` if set, else beside each package's sources)."""
    where = os.environ.get("NUMBA_CACHE_DIR")
    if where:
        return any(Path(where).rglob("*.nbi"))
    roots = [Path(importlib.util.find_spec(name).origin).parent for name in _KERNEL_PACKAGES]
    return any(any(root.rglob("__pycache__/*.nbi")) for root in roots)


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from vform_env.suites import ScenarioChangedError

    if args.command is None:
        parser.print_help()
        return 0
    if args.command not in _NO_KERNELS and not kernels_cached():
        # The first run compiles every kernel it calls (about a minute on 2 cores); said once,
        # at once, so that a silent minute does not look like a hang.
        print(
            "vform: compiling the numba kernels on this first run (about a minute, once; "
            "later runs load them from the cache)",
            file=sys.stderr,
        )
    try:
        with warnings.catch_warnings():  # restores the default display on the way out
            # A model of unknown provenance, or one allowed to mismatch: one line, like errors.
            warnings.showwarning = lambda message, *_, **__: print(
                f"vform {args.command}: warning: {one_line(message)}", file=sys.stderr
            )
            return int(args.handler(args) or 0)
    except BrokenPipeError:
        # `vform scenarios | head -1`: the reader left, which is not an error of ours. Point
        # stdout at /dev/null so that the interpreter's final flush does not complain again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (*_USER_ERRORS, ScenarioChangedError) as exc:
        print(f"vform {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
