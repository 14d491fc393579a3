"""The runs of a parent run (a study's trials, a pipeline's arms): the one query that finds them,
the process that writes each, and ending those whose process stopped before it could."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

from mlflow.tracking import MlflowClient

from snnstudy.records import ERROR_TAG, PARENT_TAG, PROCESS_TAG, STATE_TAG

from .store import with_retry


def child_filter(parent_id: str, status: str | None = "FINISHED", tags: Mapping[str, str] | None = None) -> str:
    """The MLflow search filter for the runs of one parent run: of ``status`` (None: any) and
    with these tag values. The one place that query is written."""
    parts = [f"tags.`{PARENT_TAG}` = '{parent_id}'"]
    parts += [f"tags.`{k}` = '{v}'" for k, v in (tags or {}).items()]
    if status is not None:
        parts.append(f"attributes.status = '{status}'")
    return " and ".join(parts)


def child_runs(c: MlflowClient, experiment_ids: Sequence[str], parent_id: str, status: str | None = "FINISHED",
               tags: Mapping[str, str] | None = None, order: str = "ASC") -> list:
    """The runs of one parent run (see :func:`child_filter`), oldest first unless ``order="DESC"``."""
    return c.search_runs(list(experiment_ids), child_filter(parent_id, status, tags),
                         order_by=[f"attributes.start_time {order}"], max_results=5000)


def process_label(pid: int | None = None) -> str:
    """host:pid, the writer of a run or trial (a study's workers are processes on one host)."""
    return f"{os.uname().nodename}:{pid or os.getpid()}"


def _gone(label: str, stopped: set[str]) -> bool:
    host, _, pid = label.rpartition(":")
    if label in stopped:
        return True
    if host != os.uname().nodename or not pid.isdigit():
        return False  # another machine's worker: its heartbeat decides
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


def end_abandoned_runs(c: MlflowClient, parent_run_id: str, stopped: set[str], why: str) -> list[str]:
    """End as KILLED the child runs of ``parent_run_id`` still RUNNING although the process that
    wrote them has stopped (one of ``stopped``, or dead on this host). A stop request can land
    where no clean-up of the run itself can follow: inside its creation, or inside its own
    clean-up. Returns the ended run ids."""
    exp = c.get_run(parent_run_id).info.experiment_id
    ended = []
    for r in child_runs(c, [exp], parent_run_id, status="RUNNING"):
        label = r.data.tags.get(PROCESS_TAG)
        if label is None or not _gone(label, stopped):
            continue
        end_killed(c, r.info.run_id, why)
        ended.append(r.info.run_id)
    return ended


def end_killed(c: MlflowClient, run_id: str, why: str) -> None:
    """End a run whose process can no longer end it: state failed, the reason, status KILLED."""
    with_retry(lambda: c.set_tag(run_id, STATE_TAG, "failed"))
    with_retry(lambda: c.set_tag(run_id, ERROR_TAG, why))
    with_retry(lambda: c.set_terminated(run_id, "KILLED"))
