"""MLflow records: one run per training run, params from the resolved config, metrics per epoch."""

from __future__ import annotations

import contextlib
import os
import tempfile
import traceback
from collections.abc import Mapping
from pathlib import Path

import mlflow
from mlflow.entities import Metric, Param, RunStatus, RunTag
from mlflow.tracking import MlflowClient

from snnstudy.records import (
    ARM_TAG,
    COMMAND_TAG,
    COMMIT_TAG,
    ERROR_TAG,
    KIND_TAG,
    MACHINE_TAG,
    PARENT_TAG,
    PRUNED_TAG,
    STATE_TAG,
)
from snnstudy.redact import redact

__all__ = ["ARM_TAG", "KIND_TAG", "STATE_TAG", "redact"]


class StoppedEarly(Exception):  # noqa: N818 - a state, not an error
    """Raised to stop a run on purpose (a pruner did): recorded as pruned, not failed."""


def provenance() -> dict[str, str]:
    """Tags that say what produced a record: the code's commit, the machine, the command."""
    import platform
    import subprocess
    import sys

    import torch

    here = Path(__file__).resolve().parent
    commit = "unknown"
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        if rev.returncode == 0:
            commit = rev.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10).stdout.strip()
            commit += "-dirty" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        pass
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return {
        COMMIT_TAG: commit,
        MACHINE_TAG: f"{platform.node()}: {os.cpu_count()} x {cpu}, GPU {gpu}, "
                            f"Python {platform.python_version()}, torch {torch.__version__}",
        COMMAND_TAG: redact(" ".join(["python -m snnstudy", *sys.argv[1:]]))[:5000],
    }


def flatten(d: Mapping, prefix: str = "") -> dict[str, str]:
    """Dotted keys of a nested mapping (passwords in URLs masked); lists become strings."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{str(k).lstrip('+~')}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = redact(str(v))
    return out


def log_params(c: MlflowClient, run_id: str, params: Mapping[str, str]) -> None:
    items = [Param(k, v[:6000]) for k, v in params.items()]
    for i in range(0, len(items), 100):  # MLflow takes at most 100 params per batch
        c.log_batch(run_id, params=items[i : i + 100])


def client(uri: str) -> MlflowClient:
    mlflow.set_tracking_uri(uri)
    return MlflowClient(tracking_uri=uri)


def experiment_id(c: MlflowClient, name: str, artifact_root: str | None) -> str:
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = None
    if artifact_root:
        location = Path(artifact_root).expanduser().resolve().as_uri()
    try:
        return c.create_experiment(name, artifact_location=location)
    except mlflow.exceptions.MlflowException:  # created concurrently by another process
        return c.get_experiment_by_name(name).experiment_id


class Run:
    """A context manager around one MLflow run, ended FAILED with the error text on exceptions."""

    def __init__(self, tracking: Mapping, tags: Mapping[str, str], params: Mapping[str, str],
                 run_name: str | None = None, parent_run_id: str | None = None):
        self.client = client(tracking["uri"])
        self.experiment_id = experiment_id(self.client, tracking["experiment"], tracking.get("artifact_root"))
        all_tags = dict(tags)
        if parent_run_id:
            all_tags[PARENT_TAG] = parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=run_name, tags=all_tags)
        self.run_id = run.info.run_id
        log_params(self.client, self.run_id, params)

    def __enter__(self) -> Run:
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is None:
            self.client.set_tag(self.run_id, STATE_TAG, "complete")
            self.client.set_terminated(self.run_id, RunStatus.to_string(RunStatus.FINISHED))
            return False
        if isinstance(exc, StoppedEarly):
            self.client.set_tag(self.run_id, STATE_TAG, "pruned")
            self.client.set_tag(self.run_id, PRUNED_TAG, redact(str(exc))[:5000])
            self.client.set_terminated(self.run_id, "KILLED")
            return False
        text = "".join(traceback.format_exception_only(exc_type, exc)).strip()
        self.client.set_tag(self.run_id, STATE_TAG, "failed")
        self.client.set_tag(self.run_id, ERROR_TAG, redact(text)[:5000])
        self.client.set_terminated(self.run_id, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
        return False

    def log_metrics(self, metrics: Mapping[str, float], step: int = 0) -> None:
        import time

        now = int(time.time() * 1000)
        self.client.log_batch(
            self.run_id, metrics=[Metric(k, float(v), now, step) for k, v in metrics.items()]
        )

    def set_tags(self, tags: Mapping[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_figure(self, fig, name: str) -> None:
        import matplotlib.pyplot as plt

        self.client.log_figure(self.run_id, fig, name)
        plt.close(fig)

    def log_artifact(self, path: str | Path) -> None:
        self.client.log_artifact(self.run_id, str(path))

    def log_text(self, text: str, name: str) -> None:
        self.client.log_text(self.run_id, text, name)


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
        path = mlflow.artifacts.download_artifacts(run_id=spec, artifact_path="model.pt", dst_path=dest,
                                                   tracking_uri=tracking["uri"])
    except Exception as exc:
        raise ValueError(f"arm.init.{arm}: run {spec} has no model.pt artifact ({exc})") from exc
    return Path(path), spec
