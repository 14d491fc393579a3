"""The MLflow experiment runs are filed under: created once under the store's lock, marked as
model training, with the runs table the printed links open."""

from __future__ import annotations

from pathlib import Path

import mlflow
from mlflow.tracking import MlflowClient

from snnstudy.records import (
    EXPERIMENT_KIND_TAG,
    EXPERIMENT_KIND_TRAINING,
    LATENCY_EVENT_MS,
    LATENCY_SAMPLE_MS,
    TEST_ACCURACY,
    VAL_ACCURACY,
    VIEW_TAG,
)

from .locks import file_lock, lock_path


def experiment_id(c: MlflowClient, name: str, artifact_root: str | None) -> str:
    """The id of experiment ``name``, created (under the store's lock) if missing; both new and
    older experiments are marked as model training, which MLflow 3's UI opens on the runs."""
    with file_lock(lock_path(c.tracking_uri)):
        exp = c.get_experiment_by_name(name)
        if exp is None:
            location = None
            if artifact_root:
                location = Path(artifact_root).expanduser().resolve().as_uri()
            try:
                return c.create_experiment(name, artifact_location=location,
                                           tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND_TRAINING, VIEW_TAG: runs_view()})
            except mlflow.exceptions.MlflowException:  # created by a process not using the lock
                exp = c.get_experiment_by_name(name)
        if EXPERIMENT_KIND_TAG not in exp.tags:
            c.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND_TRAINING)
        if exp.tags.get(VIEW_TAG) != runs_view():
            c.set_experiment_tag(exp.experiment_id, VIEW_TAG, runs_view())
        return exp.experiment_id


def runs_view() -> str:
    """The runs table of the printed links: accuracy and event-engine latency as columns, the
    newest run first (column ids as the MLflow UI writes them: ``metrics.`NAME```)."""
    import json

    columns = [f"metrics.`{m}`" for m in (VAL_ACCURACY, TEST_ACCURACY, LATENCY_EVENT_MS, LATENCY_SAMPLE_MS)]
    return json.dumps({"selectedColumns": columns, "columnOrder": columns, "orderByKey": "attributes.start_time",
                       "orderByAsc": False}, separators=(",", ":"))
