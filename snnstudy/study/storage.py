"""The Optuna storage: RDB (a small pool per worker), journal or in-memory; the heartbeat beaten around ask/tell; the store checks and the one-line fault message."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Mapping
from pathlib import Path

import optuna
from optuna.trial import TrialState

from snnstudy import tracking
from snnstudy.errors import (
    ConfigError,
    StoreFault,
    first_line,
    root_cause_line,
    store_fault,
)
from snnstudy.records import (
    ERROR_ATTR,
)

log = logging.getLogger(__name__)


HEARTBEAT_S = 10
GRACE_S = 30


# --------------------------------------------------------------------------------------------
# Optuna plumbing
# --------------------------------------------------------------------------------------------


def _pool() -> dict:
    """No connection pool for a database server: a worker holds a connection only while it reads
    or writes the study (milliseconds between trials and epochs), so 100 workers stay far below
    PostgreSQL's default max_connections of 100. (Optuna opens two at once when it starts, so a
    pool of one would deadlock it.)"""
    from sqlalchemy.pool import NullPool

    return {"poolclass": NullPool}


def make_storage(url: str, heartbeat_s: int = HEARTBEAT_S, grace_s: int = GRACE_S) -> optuna.storages.BaseStorage:
    """An RDB storage with heartbeats (sqlite, PostgreSQL, MySQL), or ``journal:///PATH``: Optuna's
    journal file, safe for many processes on one host's local disk but without heartbeats (a
    worker killed without a signal leaves its trial RUNNING)."""
    if url.startswith("journal://"):
        path = url[len("journal://"):]
        if not path.startswith("/"):
            raise ConfigError("sweep.storage", url, "journal:///ABSOLUTE/PATH.log (three slashes: a local file)")
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(path))
    return optuna.storages.RDBStorage(
        url,
        engine_kwargs=None if url.startswith("sqlite") else _pool(),
        heartbeat_interval=int(heartbeat_s),
        grace_period=int(grace_s),
        heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=2),
    )


def fail_stale(study: optuna.Study) -> None:
    """Optuna's ``fail_stale_trials``, for the trials that never beat as well.

    Optuna only fails a RUNNING trial whose last beat is older than the grace period, and a trial
    with no beat at all never: a worker that died between ask and its first beat (SIGKILL, a lost
    node, the store going down at that moment) left the study waiting on it for ever. Such a trial
    is given one beat here on its worker's behalf: if the worker lives, its own beats follow; if
    not, the trial goes stale one grace period later like any other (and is re-run)."""
    backend = getattr(study._storage, "_backend", study._storage)  # load_study wraps it in a cache
    if isinstance(backend, optuna.storages.RDBStorage) and backend.heartbeat_interval:
        for trial_id in _never_beaten(backend, study._study_id):
            backend.record_heartbeat(trial_id)
    optuna.storages.fail_stale_trials(study)


def _never_beaten(storage: optuna.storages.RDBStorage, study_id: int) -> list[int]:
    """The study's RUNNING trials without a heartbeat row (Optuna's own tables: no public call)."""
    from optuna.storages._rdb import models

    beats = models.TrialHeartbeatModel
    with contextlib.closing(storage.scoped_session()) as session:
        rows = (session.query(models.TrialModel.trial_id)
                .outerjoin(beats, beats.trial_id == models.TrialModel.trial_id)
                .filter(models.TrialModel.study_id == study_id, models.TrialModel.state == TrialState.RUNNING,
                        beats.trial_heartbeat_id.is_(None))
                .all())
    return [trial_id for (trial_id,) in rows]


def counted(study: optuna.Study) -> tuple[int, int]:
    """(trials that count towards n_trials, trials still running).

    A trial counts once it completed, was pruned, failed with an error of its own, or is running.
    A trial failed because its worker died or was interrupted (no error attribute) does not
    count: its re-run does.
    """
    n = running = 0
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.RUNNING:
            running += 1
            n += 1
        elif t.state in (TrialState.COMPLETE, TrialState.PRUNED):
            n += 1
        elif t.state == TrialState.FAIL and ERROR_ATTR in t.user_attrs:
            n += 1
    return n, running


def _beats(sweep: Mapping) -> tuple[int, int]:
    return int(sweep.get("heartbeat_s") or HEARTBEAT_S), int(sweep.get("grace_s") or GRACE_S)


class _Heartbeat:
    """Keeps a trial's heartbeat fresh while it trains (ask/tell does not do this itself)."""

    def __init__(self, storage, trial_id: int, interval: int = HEARTBEAT_S):
        self.storage, self.trial_id, self.stop = storage, trial_id, threading.Event()
        self.interval = interval
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self):
        while not self.stop.is_set():
            with contextlib.suppress(Exception):  # a missed beat only shortens the grace
                self.storage.record_heartbeat(self.trial_id)
            self.stop.wait(self.interval)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


#: A worker's exit status after a store fault: the main process stops the study instead of
#: starting a replacement that would fail the same way.
STORE_FAULT_STATUS = 3


def fault_line(exc: BaseException, spec) -> str:
    """One line naming the store a fault came from (its URL redacted) and what it said."""
    if isinstance(exc, StoreFault):
        return str(exc)
    try:  # a deleted SQLite file says "attempt to write a readonly database": name the cause
        check_files(spec)
    except StoreFault as gone:
        return str(gone)
    kind = store_fault(exc)
    where = {"optuna": f"the Optuna storage sweep.storage={tracking.redact(spec.storage)}",
             "mlflow": f"the MLflow store tracking.uri={tracking.redact(spec.tracking['uri'])}",
             "disk": f"the disk ({getattr(exc, 'filename', None) or spec.output_dir})"}.get(
                 kind, f"a store of the study (sweep.storage={tracking.redact(spec.storage)}, "
                       f"tracking.uri={tracking.redact(spec.tracking['uri'])})")
    return (f"study {spec.study_name} stopped: {where} failed ({tracking.redact(root_cause_line(exc))[:300]}); "
            "the running trials are queued again; fix the store and run the same command to resume")


def check_files(spec) -> None:
    """The SQLite files of the study's stores still exist. A deleted one reads as an empty store
    through a new connection, while an open connection goes on writing into the deleted file:
    both would end in "done" with the records lost."""
    for key, url, what in (("sweep.storage", spec.storage, "Optuna storage"),
                           ("tracking.uri", spec.tracking["uri"], "MLflow store")):
        if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists():
            raise StoreFault(f"study {spec.study_name} stopped: the {what} {key}={tracking.redact(url)} is gone (its "
                             "file was deleted while the study ran); the records in it are lost")


def check_storage(spec) -> None:
    """The study's stores are still there and its storage still holds the study."""
    check_files(spec)
    url = spec.storage
    try:
        optuna.load_study(study_name=spec.study_name, storage=make_storage(url, *_beats(spec.sweep)))
    except Exception as exc:
        raise StoreFault(f"study {spec.study_name} stopped: the Optuna storage sweep.storage={tracking.redact(url)} "
                         f"cannot be read ({tracking.redact(first_line(exc))[:300]})") from None
