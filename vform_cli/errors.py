"""The command line's own error type."""


class UsageError(Exception):
    """Bad input from the command line: printed on one line, exit status 2."""
