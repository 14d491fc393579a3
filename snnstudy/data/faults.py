"""Bad files: which faults are the file's own (cached as skips) and which pass (retried next run).

A content fault (a wrong format, a truncated or corrupt file, a label file with nonsense in it)
stays until the file changes, so it is cached with the decoded samples. A transient fault (no
read permission, an I/O error, a file or mount that is gone) may be fixed without touching the
file, so it is never cached: the file is read again on the next run.
"""

from __future__ import annotations

import errno
import logging
from pathlib import Path

from snnstudy.errors import StopError

from .readers.errors import DataFormatError

log = logging.getLogger(__name__)

TRANSIENT = "skipped (transient, will retry)"

# Raised by a reader on content it cannot trust (the readers' own type first; the rest are what
# numpy / scipy / struct raise on garbage that slipped past a reader's checks, e.g. a labels
# CSV holding 1e30 or inf).
CONTENT_ERRORS = (DataFormatError, ValueError, OverflowError, EOFError)
FAULTS = (OSError, *CONTENT_ERRORS)
_TRANSIENT_ERRNOS = {errno.EACCES, errno.EPERM, errno.EIO, errno.ENOENT, errno.ESTALE, errno.ENODEV,
                     errno.ENXIO, errno.ETIMEDOUT, errno.EAGAIN, errno.EBUSY, errno.EINTR, errno.ENOTCONN,
                     errno.EHOSTDOWN, errno.ECONNRESET, errno.ENOMEDIUM}


def is_transient(exc: BaseException) -> bool:
    """An OS-level fault anywhere in the chain (readers wrap some, e.g. 'cannot read labels')."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and (
            isinstance(exc, PermissionError | FileNotFoundError | TimeoutError | ConnectionError)
            or exc.errno in _TRANSIENT_ERRNOS
        ):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


class EmptySplitError(StopError, ValueError):
    """No training recordings are left: every file was skipped, or none has a usable label."""


#: How many skipped files are logged one by one before the rest are only counted.
SHOWN = 5


class Skips:
    """The files a load leaves out, each as one line ``path: reason``, content or transient."""

    def __init__(self, on_error: str = "skip"):
        self.on_error = on_error
        self.content: list[str] = []
        self.transient: list[str] = []

    def add(self, path: str | Path, exc: BaseException) -> str:
        """Record (or, with ``data.on_error=fail``, raise) a fault of one file; returns its line."""
        if self.on_error == "fail":
            if isinstance(exc, DataFormatError):
                raise exc
            raise DataFormatError(path, _what(exc)) from exc
        if is_transient(exc):
            line = f"{path}: {TRANSIENT}: {type(_root(exc)).__name__}: {_root(exc)}"
            self.transient.append(line)
        else:
            line = str(exc) if isinstance(exc, DataFormatError) else f"{path}: {_what(exc)}"
            self.content.append(line)
        self._warn("skipping %s", line)
        return line

    def cached(self, path: str | Path, line: str):
        """A content skip remembered by the cache (the file has not changed since)."""
        if self.on_error == "fail":
            raise DataFormatError(path, line.removeprefix(f"{path}: "))
        self.content.append(line)
        self._warn("skipping %s (as when it was cached)", line)

    def _warn(self, fmt: str, line: str) -> None:
        """The first few skips one line each; past them, one line says the rest are only counted
        (a data root of 10,000 bad files must not print 10,000 lines; the run lists them all)."""
        n = len(self.lines)
        if n <= SHOWN:
            log.warning(fmt, line)
        elif n == SHOWN + 1:
            log.warning("more files are skipped: counted, not shown one by one (the run's skipped_files.txt "
                        "lists them all)")

    @property
    def lines(self) -> list[str]:
        return self.content + self.transient


def _root(exc: BaseException) -> BaseException:
    """The OS error behind a wrapped one (for the transient line)."""
    cur, seen = exc, set()
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError):
            return cur
        cur = cur.__cause__ or cur.__context__
    return exc


def _what(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if not isinstance(exc, DataFormatError) else exc.what


def summary(lines: list[str]) -> str:
    """'12 files skipped: 10 content (e.g. ...), 2 transient (will retry)' for a one-line message."""
    transient = [s for s in lines if TRANSIENT in s]
    content = [s for s in lines if s not in transient]
    parts = []
    if content:
        parts.append(f"{len(content)} unreadable or corrupt (e.g. {content[0]})")
    if transient:
        parts.append(f"{len(transient)} transient faults that the next run retries (e.g. {transient[0]})")
    return f"{len(lines)} file(s) skipped: " + "; ".join(parts)
