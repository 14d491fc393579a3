"""One exception type for unreadable input, so callers can skip-and-report or fail per config."""

from __future__ import annotations

from pathlib import Path

from snnstudy.errors import StopError


class DataFormatError(StopError, ValueError):
    """A file is not what its reader expects; the message always names the file."""

    def __init__(self, path: str | Path, what: str):
        self.path = str(path)
        self.what = what
        super().__init__(f"{self.path}: {what}")
