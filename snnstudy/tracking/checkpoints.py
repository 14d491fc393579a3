"""``arm.init.ARM=...``: a checkpoint named by a file path, an MLflow run id, or ``latest``."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import mlflow

from snnstudy.records import ARM_TAG, CHECKPOINT_ARTIFACT, KIND_TAG

from .store import client


def resolve_checkpoint(spec: str, arm: str, tracking: Mapping) -> tuple[Path, str]:
    """(checkpoint path, source) from a file path, an MLflow run id, or "latest" (the newest
    finished run of ``arm``); source is the run id, or the path for a plain file."""
    spec = str(spec)
    if os.path.exists(os.path.expanduser(spec)):
        return Path(spec).expanduser(), spec
    c = client(tracking["uri"])
    if spec == "latest":
        exp = c.get_experiment_by_name(tracking["experiment"])
        runs = [] if exp is None else c.search_runs(
            [exp.experiment_id],
            filter_string=f"tags.`{ARM_TAG}` = '{arm}' and tags.`{KIND_TAG}` = 'run' "
                          "and attributes.status = 'FINISHED'",
            order_by=["attributes.start_time DESC"],
            max_results=1,
        )
        if not runs:
            raise ValueError(
                f"arm.init.{arm}=latest: no finished {arm} run in experiment "
                f"{tracking['experiment']!r} at {tracking['uri']}; train one first (arm={arm})"
            )
        spec = runs[0].info.run_id
    try:
        c.get_run(spec)
    except mlflow.exceptions.MlflowException as exc:
        raise ValueError(
            f"arm.init.{arm}={spec!r} is neither an existing file nor an MLflow run id at {tracking['uri']}"
        ) from exc
    dest = tempfile.mkdtemp(prefix=f"snnstudy-{arm}-")
    try:
        path = mlflow.artifacts.download_artifacts(run_id=spec, artifact_path=CHECKPOINT_ARTIFACT, dst_path=dest,
                                                   tracking_uri=tracking["uri"])
    except Exception as exc:
        raise ValueError(f"arm.init.{arm}: run {spec} has no model.pt artifact ({exc})") from exc
    return Path(path), spec
