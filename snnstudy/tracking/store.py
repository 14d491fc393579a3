"""The MLflow store: a client opened safely on first use, the retries of a store other processes
write at the same time, and a store's faults as one redacted line (``TrackingError``)."""

from __future__ import annotations

import contextlib
import logging
import os
import time

import mlflow
from mlflow.tracking import MlflowClient

from snnstudy.errors import StopError, first_line
from snnstudy.redact import redact

from .locks import file_lock, lock_path

# MLflow's SQL store logs every database error with its full traceback before raising it; the
# error reaches us, and a store fault ends the command with one line naming the store.
logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)


class TrackingError(StopError, RuntimeError):
    """The tracking store cannot be reached or created; the message names the (redacted) URI."""


# Errors of two processes creating one fresh schema at once (tables, alembic's version row).
_RACE_TEXTS = ("already exists", "duplicate column", "online migration", "database is locked", "unique constraint")
_READY: set[str] = set()  # stores this process has opened under the lock


def with_retry(what, attempts: int = 4):
    """``what()``, retried on the transient errors of a store another process writes at the same time."""
    for attempt in range(attempts):
        try:
            return what()
        except Exception as exc:
            if attempt == attempts - 1 or not any(t in str(exc).lower() for t in _RACE_TEXTS):
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def locked_first_use(uri: str) -> None:
    """Open the store at ``uri`` (creating its schema if it is new) under ``file_lock``, retrying
    the errors of a concurrent creation; once per process and store."""
    if uri in _READY:
        return
    with file_lock(lock_path(uri)), _few_retries():
        try:
            with_retry(lambda: MlflowClient(tracking_uri=uri).search_experiments(max_results=1))
        except Exception as exc:
            raise TrackingError(f"tracking.uri={redact(uri)}: cannot open the MLflow store: "
                                f"{store_error_text(exc)}"[:2000]) from None
    _READY.add(uri)


#: Database drivers by module name: what to install when SQLAlchemy cannot import one.
DRIVERS = {"psycopg": "psycopg[binary]", "psycopg2": "psycopg2-binary", "pymysql": "pymysql"}


def store_error_text(exc: BaseException) -> str:
    """A store's error as one redacted line, with the package to install for a missing driver."""
    root = exc
    while root.__cause__ is not None or root.__context__ is not None:
        if isinstance(root, ImportError):
            break
        root = root.__cause__ or root.__context__
    if isinstance(root, ImportError) and root.name:
        package = DRIVERS.get(root.name.split(".")[0], root.name)
        return f"no database driver {root.name!r}: pip install '{package}'"
    return redact(first_line(exc) or type(exc).__name__)


#: The first request to a store: MLflow's defaults (7 HTTP retries with backoff factor 2; 10
#: database connection attempts) take minutes to report a store that is not there. Later requests
#: keep MLflow's (or the user's) values.
FIRST_USE_HTTP = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
                  "MLFLOW_HTTP_REQUEST_TIMEOUT": "20"}
FIRST_USE_DB_ATTEMPTS = 4


@contextlib.contextmanager
def _few_retries():
    import mlflow.store.db.utils as db_utils

    saved = {k: os.environ.get(k) for k in FIRST_USE_HTTP}
    os.environ.update({k: v for k, v in FIRST_USE_HTTP.items() if saved[k] is None})
    attempts = getattr(db_utils, "MAX_RETRY_COUNT", None)
    if attempts is not None:
        db_utils.MAX_RETRY_COUNT = min(attempts, FIRST_USE_DB_ATTEMPTS)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
        if attempts is not None:
            db_utils.MAX_RETRY_COUNT = attempts


def client(uri: str) -> MlflowClient:
    """A client of the store at ``uri``, opened safely on first use (see ``locked_first_use``)."""
    from snnstudy.progress import interactive

    if not interactive():  # MLflow's own artifact download bars, in a log file
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    mlflow.set_tracking_uri(uri)
    locked_first_use(uri)
    return MlflowClient(tracking_uri=uri)
