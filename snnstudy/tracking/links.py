"""Where to see the records: the command that opens the MLflow UI, links to a run and to an
experiment's runs table, and the summary lines a command ends with."""

from __future__ import annotations

import shlex
from collections.abc import Sequence
from pathlib import Path

from snnstudy.records import VIEW_NAME
from snnstudy.redact import redact


def ui_command(uri: str) -> str:
    """The command that shows the records at ``uri`` (passwords masked)."""
    if uri.startswith(("http://", "https://")):
        return f"open {redact(uri)} in a browser (a tracking server)"
    return "mlflow ui --backend-store-uri " + shlex.quote(redact(uri))


#: MLflow 3's UI opens in its GenAI mode unless the link asks for model training.
_ML_VIEW = "workflowType=machine_learning"


def _ui_base(uri: str) -> str:
    return (redact(uri) if uri.startswith(("http://", "https://")) else "http://127.0.0.1:5000").rstrip("/")


def run_url(uri: str, experiment: str, run_id: str) -> str:
    """The run's page (Model-training view), on the tracking server or ``mlflow ui``'s default address."""
    return f"{_ui_base(uri)}/#/experiments/{experiment}/runs/{run_id}?{_ML_VIEW}"


def experiment_url(uri: str, experiment: str) -> str:
    """The experiment's runs table with accuracy and latency columns (the saved view ``VIEW_NAME``)."""
    return f"{_ui_base(uri)}/#/experiments/{experiment}/runs?viewStateShareKey={VIEW_NAME}&{_ML_VIEW}"


def summary_lines(title: str, figures: Sequence[str], output_dir: str | Path | None, run_id: str,
                  uri: str, experiment: str | None = None) -> list[str]:
    """The lines a command ends with: ``title``, its ``figures``, the output folder, the MLflow
    run, and how to see it. Reusable for studies and pipelines (the parent run)."""
    lines = [title, *(f"  {f}" for f in figures)]
    if output_dir is not None:
        lines.append(f"  outputs:    {Path(output_dir).resolve()}")
    lines.append(f"  MLflow run: {run_id}" + (f" (experiment {experiment})" if experiment else ""))
    lines.append(f"  view:       {ui_command(uri)}")
    if experiment:
        lines.append(f"              then {run_url(uri, experiment, run_id)}")
        lines.append(f"              all runs: {experiment_url(uri, experiment)}")
    return [redact(line) for line in lines]
