"""The command line's own error type, and how any error becomes one line on stderr."""

from __future__ import annotations

__all__ = ["UsageError", "one_line"]


class UsageError(Exception):
    """Bad input from the command line: printed on one line, exit status 2."""


def one_line(exc: BaseException) -> str:
    """``exc`` as a single line: an ``OSError`` as ``PATH: reason``, any message's line
    breaks folded, the class name when there is no message."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        text = f"{exc.filename}: {exc.strerror}"
        if exc.filename2 is not None:
            text += f" (-> {exc.filename2})"
    else:
        text = str(exc)
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return "; ".join(lines) or type(exc).__name__
