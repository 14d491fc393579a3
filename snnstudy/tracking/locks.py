"""Locks that serialise one machine's processes around a store's one-time steps (creating its
schema, its experiments), so several workers may start on a fresh store at once."""

from __future__ import annotations

import contextlib
import hashlib
import tempfile
from pathlib import Path


@contextlib.contextmanager
def file_lock(path: str | Path):
    """Hold an exclusive advisory lock (``fcntl.flock``) on ``path`` (created if missing).

    Serialises processes of one machine around a one-time step, such as creating a database
    schema; it is released when the block ends or the process dies.
    """
    import fcntl

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def lock_path(uri: str) -> Path:
    """The lock file of a store: beside a sqlite database file, else one per URI in the temp dir."""
    if uri.startswith("sqlite:///"):
        db = Path(uri[len("sqlite:///"):].split("?", 1)[0])
        if str(db) and db.parent.is_dir():
            return db.with_name(db.name + ".lock")
    digest = hashlib.sha256(uri.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"snnstudy-mlflow-{digest}.lock"
