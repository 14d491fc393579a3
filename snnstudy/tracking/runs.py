"""One MLflow run per training run: its params from the resolved config, the tags that say what
produced it, and ``Run``, which ends it as complete, pruned or failed."""

from __future__ import annotations

import contextlib
import os
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path

from mlflow.entities import Metric, Param, RunStatus, RunTag
from mlflow.tracking import MlflowClient

from snnstudy.cbuild import cpu_model
from snnstudy.records import (
    COMMAND_TAG,
    COMMIT_TAG,
    ERROR_TAG,
    MACHINE_TAG,
    PARENT_TAG,
    PROCESS_TAG,
    PRUNED_TAG,
    STATE_TAG,
)
from snnstudy.redact import redact

from .children import process_label
from .experiments import experiment_id
from .models import log_model
from .store import client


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
    cpu = cpu_model()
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
    items = [Param(k, redact(v)[:6000]) for k, v in params.items()]
    for i in range(0, len(items), 100):  # MLflow takes at most 100 params per batch
        c.log_batch(run_id, params=items[i : i + 100])


class Run:
    """A context manager around one MLflow run, ended FAILED with the error text on exceptions.

    Every text it writes (params, tags, texts, the error) is redacted first.
    """

    def __init__(self, tracking: Mapping, tags: Mapping[str, str], params: Mapping[str, str],
                 run_name: str | None = None, parent_run_id: str | None = None):
        self.uri = tracking["uri"]
        self.client = client(self.uri)
        self.experiment_id = experiment_id(self.client, tracking["experiment"], tracking.get("artifact_root"))
        all_tags = {k: redact(v) for k, v in tags.items()} | {PROCESS_TAG: process_label()}
        if parent_run_id:
            all_tags[PARENT_TAG] = parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=redact(run_name) if run_name else None,
                                     tags=all_tags)
        self.run_id = run.info.run_id
        self.run_name = run.info.run_name
        self.model_id: str | None = None  # the logged model, once there is one (its page lists its figures)
        try:  # a stop request or error before __enter__ must not leave the new run RUNNING
            log_params(self.client, self.run_id, params)
        except BaseException as exc:
            with contextlib.suppress(Exception):
                self.__exit__(type(exc), exc, exc.__traceback__)
            raise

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

    def log_metrics(self, metrics: Mapping[str, float], step: int = 0, of_model: bool = False) -> None:
        """Log ``metrics`` at ``step``: the epoch for curves, MLflow's default 0 for a figure
        measured once (the UI shows those as values, not as one point of a curve). ``of_model``:
        they describe the logged model too, and its page lists them."""
        now = int(time.time() * 1000)
        model_id = self.model_id if of_model else None
        self.client.log_batch(
            self.run_id, metrics=[Metric(k, float(v), now, step, model_id=model_id) for k, v in metrics.items()]
        )

    def set_tags(self, tags: Mapping[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, redact(v)) for k, v in tags.items()])

    def log_figure(self, fig, name: str) -> None:
        import matplotlib.pyplot as plt

        self.client.log_figure(self.run_id, fig, name)
        plt.close(fig)

    def log_artifact(self, path: str | Path) -> None:
        self.client.log_artifact(self.run_id, str(path))

    def log_text(self, text: str, name: str) -> None:
        self.client.log_text(self.run_id, redact(text), name)

    def log_model(self, model, inputs: Sequence, params: Mapping[str, str] = ()) -> str:
        """Log ``model`` as this run's MLflow model (see ``log_model``) with ``params`` on its page;
        returns its model id."""
        self.model_id = log_model(self.client, self.experiment_id, self.run_id, model, inputs)
        if params:
            self.client.log_model_params(self.model_id, {k: redact(str(v))[:6000] for k, v in params.items()})
        return self.model_id
