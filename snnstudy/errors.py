"""The project's user-facing error types: one line, naming the key or the file."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config value that is not allowed; raised before any data is loaded or any record made.

    The command line prints ``str(exc)`` alone (no traceback) and exits with status 2.
    """

    def __init__(self, key: str, value, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"{key}={value!r}: {allowed}")
