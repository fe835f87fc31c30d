"""User-facing errors and their exit codes (README's table).

`TsidError` is bad input or a refused operation: the CLI prints its one-line message (naming the
file, line, column or channel) to stderr and exits with the error's `exit_code` without a
traceback: 2 bad input (a file-system fault too: `FileFault`), 3 workspace locked
(`WorkspaceLocked`), 4 an estimation failed (`FitFailed`); 1 the compiled backend failed on a
model (`BackendFailed`: a bug, said in one line with the way round it). `fault(err, path, doing)` turns an
`OSError` into a `FileFault` naming the path, what was being done and the errno's meaning.
"""

from __future__ import annotations

import errno
import os

BAD_INPUT, LOCKED, FIT_FAILED, INTERRUPTED, BUG = 2, 3, 4, 130, 1
STALE = 6  # tsid status --check: a stage is stale or has not run (1 stays the code of a bug)


class TsidError(Exception):
    """Bad input or a refused operation; `str(err)` is the one line the user sees."""

    exit_code = BAD_INPUT


class WorkspaceLocked(TsidError):
    """Another tsid process holds the workspace lock; exit code 3."""

    exit_code = LOCKED


class FitFailed(TsidError):
    """An estimation could not proceed (the simulation diverges from the start values, or no
    step reduces the cost); exit code 4."""

    exit_code = FIT_FAILED


class BackendFailed(TsidError):
    """The compiled backend could not compile or run a model's kernel (numba refused the
    generated code): a tsid bug, exit code 1, with the numpy backend named as the way on."""

    exit_code = BUG


class FileFault(TsidError):
    """A file or folder that cannot be read or written (permissions, a read-only or full file
    system, a file where a folder is expected, ...); exit code 2. `errno` is the OSError's."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.errno = code


HINTS = {
    errno.ENOSPC: "the disk is full: free some space and run again",
    errno.EDQUOT: "the disk quota is used up: free some space and run again",
    errno.EROFS: "the file system is read-only",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "it is a folder, not a file",
}


def fault(err: OSError, path: os.PathLike | str | None = None, doing: str = "") -> FileFault:
    """A `FileFault` for `err`: "<path>: cannot <doing>: <strerror> (<ENAME>)[; hint]". `path`
    defaults to the error's own file name; `doing` (e.g. "write the ingest outputs") may be
    empty."""
    where = path if path is not None else (err.filename if err.filename is not None else "")
    code = err.errno
    what = err.strerror or (os.strerror(code) if code else str(err) or type(err).__name__)
    name = errno.errorcode.get(code, "") if code else ""
    line = f"{os.fsdecode(where)}: " if where != "" else ""
    line += f"cannot {doing}: " if doing else ""
    line += what + (f" ({name})" if name else "")
    if code in HINTS:
        line += f"; {HINTS[code]}"
    return FileFault(" ".join(line.split()), code)
