"""The project's user-facing error types: one line, naming the key or the file."""

from __future__ import annotations


def first_line(text) -> str:
    """The first non-blank line of ``text``: what a one-line error keeps of a longer message."""
    return next((line.strip() for line in str(text).splitlines() if line.strip()), "")


class StopError(Exception):
    """A run that cannot go on for a reason the user can act on (a store that cannot be reached,
    a corrupt file, a NaN loss): the command line prints ``str(exc)`` as one line, exit status 1.
    Each subclass's message names the key or the file."""


class StorageError(StopError, RuntimeError):
    """The study's Optuna storage cannot be opened; the message names the (redacted) URL."""


class ConfigError(ValueError):
    """A config value that is not allowed; raised before any data is loaded or any record made.

    The command line prints ``str(exc)`` alone (no traceback) and exits with status 2.
    """

    def __init__(self, key: str, value, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"{key}={value!r}: {allowed}")
