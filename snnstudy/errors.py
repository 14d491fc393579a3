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


class MissingPathError(StopError, FileNotFoundError):
    """A file or folder a config key names is not there (``data.root`` of a release not mounted,
    say): one line naming the key, exit 1, and still a FileNotFoundError to code that reads data."""


class ConfigError(ValueError):
    """A config value that is not allowed; raised before any data is loaded or any record made.

    The command line prints ``str(exc)`` alone (no traceback) and exits with status 2.
    """

    def __init__(self, key: str, value, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"{key}={value!r}: {allowed}")


class StoreFault(StopError):
    """An infrastructure fault under a study (its Optuna storage or MLflow store gone, corrupt or
    unreachable, a disk full or read-only): not the trial's fault, so the trial is queued again,
    not failed, and the study stops with this one line and a non-zero exit."""


#: Database errors that say the store itself is out of order (SQLAlchemy's and the drivers').
_DB_ERRORS = {"OperationalError", "DatabaseError", "InterfaceError", "ProgrammingError", "InternalError",
              "StorageInternalError"}
_DISK_ERRNOS = {28, 30, 122, 5}  # ENOSPC, EROFS, EDQUOT, EIO
_STORE_TEXTS = ("no such table", "unable to open database", "database disk image is malformed",
                "file is not a database", "connection refused", "could not connect", "server closed the connection",
                "max retries exceeded", "failed to establish a new connection", "readonly database",
                "terminating connection", "connection reset")


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def store_fault(exc: BaseException) -> str | None:
    """``"optuna"``, ``"mlflow"`` or ``"disk"`` when ``exc`` (or what caused it) is a fault of the
    infrastructure under a trial rather than of the trial's config; else None."""
    import traceback

    for e in _chain(exc):
        if isinstance(e, StoreFault):
            return "store"
        if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:
            return "disk"
        text = str(e).lower()
        is_db = type(e).__name__ in _DB_ERRORS and (type(e).__module__ or "").split(".")[0] in (
            "sqlalchemy", "sqlite3", "psycopg2", "psycopg", "pymysql", "optuna")
        if is_db or any(t in text for t in _STORE_TEXTS) or type(e).__name__ in ("TrackingError", "ConnectionError"):
            files = [f.filename for f in traceback.extract_tb(e.__traceback__)] if e.__traceback__ else []
            if type(e).__name__ == "TrackingError" or any("/mlflow/" in f for f in files):
                return "mlflow"
            if type(e).__name__ == "StorageInternalError" or any("/optuna/" in f for f in files):
                return "optuna"
            return "store"
    return None


def root_cause_line(exc: BaseException) -> str:
    """The first line of what started ``exc``: the driver's own words ("no such table: trials"),
    not a wrapper's guess (Optuna's "invalid data in the commit, e.g. exceeding max length")."""
    *_, root = _chain(exc)
    text = first_line(root)
    if type(root).__module__.startswith("sqlalchemy") and getattr(root, "orig", None) is not None:
        text = first_line(root.orig)
    return text or first_line(exc)


def disk_fault_line(exc: BaseException) -> str | None:
    """One line for a full, read-only or failing disk anywhere in ``exc``'s chain, naming the path
    (h5py puts it only in its message), else None."""
    import re

    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:
            path = e.filename or next(iter(re.findall(r"filename = '([^']+)'", str(e))), None)
            what = {28: "no space left on the device", 30: "the file system is read-only",
                    122: "the disk quota is exceeded", 5: "an input/output error on the device"}[e.errno]
            return f"{what}: cannot write {path or 'a file'} (free space, or point cache_dir, tracking.uri or " \
                   f"hydra.run.dir somewhere writable)"
    if any("database or disk is full" in str(e) for e in _chain(exc)):
        return ("no space left on the device: a SQLite store (tracking.uri or sweep.storage) cannot grow (free "
                "space, or point the store somewhere with room)")
    return None
