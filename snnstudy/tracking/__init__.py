"""MLflow records: one run per training run, params from the resolved config, metrics per epoch,
the trained network as an MLflow model, and the summary that tells where to find it all.

One concept per module; every name is also importable from ``snnstudy.tracking`` itself. A test
that patches a name must patch it in the module that looks it up (``tracking.runs.log_params``).
"""

from __future__ import annotations

from snnstudy.records import ARM_TAG, KIND_TAG, STATE_TAG
from snnstudy.redact import redact

from .checkpoints import resolve_checkpoint
from .children import child_filter, child_runs, end_abandoned_runs, end_killed, process_label
from .experiments import experiment_id, runs_view
from .links import experiment_url, run_url, summary_lines, ui_command
from .locks import file_lock, lock_path
from .models import EXAMPLE_STEPS, example_window, log_model, register_model
from .names import NAME_SEP, run_name, trial_run_name
from .runs import Run, StoppedEarly, flatten, log_params, provenance
from .store import (
    DRIVERS,
    FIRST_USE_DB_ATTEMPTS,
    FIRST_USE_HTTP,
    TrackingError,
    client,
    locked_first_use,
    store_error_text,
    with_retry,
)

__all__ = [
    "ARM_TAG", "DRIVERS", "EXAMPLE_STEPS", "FIRST_USE_DB_ATTEMPTS", "FIRST_USE_HTTP", "KIND_TAG", "NAME_SEP",
    "STATE_TAG", "Run", "StoppedEarly", "TrackingError", "child_filter", "child_runs", "client",
    "end_abandoned_runs", "end_killed", "example_window", "experiment_id", "experiment_url", "file_lock",
    "flatten", "lock_path", "locked_first_use", "log_model", "log_params", "process_label", "provenance",
    "redact", "register_model", "resolve_checkpoint", "run_name", "run_url", "runs_view", "store_error_text",
    "summary_lines", "trial_run_name", "ui_command", "with_retry",
]
