"""User-facing errors.

`TsidError` is bad input or a refused operation: the CLI prints its one-line message (naming the
file, line, column or channel) to stderr and exits with code 2, without a traceback.
"""


class TsidError(Exception):
    """Bad input or a refused operation; `str(err)` is the one line the user sees."""

    exit_code = 2


class WorkspaceLocked(TsidError):
    """Another tsid process holds the workspace lock."""


class FitFailed(TsidError):
    """An estimation could not proceed (the simulation diverges from the start values, or no
    step reduces the cost); exit code 4."""

    exit_code = 4
