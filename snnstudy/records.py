"""Every name a record carries: MLflow tags, metric names and prefixes, artifacts, Optuna attributes.

Jobs, studies, pipelines and reports write and read records through these names only, so a
report never needs the code that wrote a record, and renaming a record is one edit here.
"""

from __future__ import annotations

from pathlib import Path

# --- MLflow tags -------------------------------------------------------------------------------
ARM_TAG = "snnstudy.arm"
STATE_TAG = "snnstudy.state"  # complete | pruned | failed
KIND_TAG = "snnstudy.kind"  # run | trial | study | pipeline
DATA_TAG = "snnstudy.data"
CLASSES_TAG = "snnstudy.classes"
SKIPPED_TAG = "snnstudy.skipped_files"
ERROR_TAG = "snnstudy.error"
PRUNED_TAG = "snnstudy.pruned"
INIT_TAG_PREFIX = "snnstudy.init."  # + event | depth: the fusion run's extractor sources
COMMIT_TAG = "snnstudy.commit"
MACHINE_TAG = "snnstudy.machine"
COMMAND_TAG = "snnstudy.command"
STUDY_TAG = "snnstudy.study"
BEST_OF_TAG = "snnstudy.best_of"  # a run of +best_of=NAME: the study whose recommended config it trains
TRIAL_TAG = "snnstudy.trial"
BASELINE_TAG = "snnstudy.baseline"
CONFIRM_TAG = "snnstudy.confirm"  # a study's confirmation run: the seed it was trained with
FOLD_TAG = "snnstudy.fold"  # a run trained on one subject fold: the fold's number (its val subjects held out)
VERDICT_TAG = "snnstudy.verdict"  # a study's verdict: improved | no evidence | worse
VERDICT_TEXT_TAG = "snnstudy.verdict.text"  # ... as one sentence, with its interval and design
VERDICT_METHOD_TAG = "snnstudy.verdict.method"
PIPELINE_TAG = "snnstudy.pipeline"
SEED_TAG = "snnstudy.seed"
FINGERPRINT_TAG = "snnstudy.fingerprint"
PROCESS_TAG = "snnstudy.process"  # host:pid of the process that writes the run (finds abandoned runs)
PARENT_TAG = "mlflow.parentRunId"
RUN_NAME_TAG = "mlflow.runName"
# The latency figures' conditions: torch's thread count, the 1/5/15-minute load average just
# before timing, and the event engine's back end (native C kernel or the torch fallback).
LATENCY_THREADS_TAG = "snnstudy.latency.threads"
LATENCY_LOAD_TAG = "snnstudy.latency.loadavg"
LATENCY_EVENT_BACKEND_TAG = "snnstudy.latency.event_backend"
# The vector level of the C kernels the run used (baseline | avx2 | avx512, or none: pure torch).
ISA_TAG = "snnstudy.isa"

# --- MLflow experiment tags --------------------------------------------------------------------
# MLflow 3's UI shows an experiment as model training (not GenAI evaluations) with this tag.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND_TRAINING = "custom_model_development"
# A saved runs-table view (what the UI's "Share" stores): the links we print open the experiment
# on it, with ?workflowType=machine_learning, since the UI's mode is a per-browser setting that
# defaults to GenAI. Its value is JSON (see tracking.runs_view).
VIEW_NAME = "snnstudy"
VIEW_TAG = f"mlflow.sharedViewState.{VIEW_NAME}"

# --- Metrics -----------------------------------------------------------------------------------
TRAIN_LOSS, TRAIN_ACCURACY = "train/loss", "train/accuracy"
VAL_LOSS, VAL_ACCURACY = "val/loss", "val/accuracy"
TEST_LOSS, TEST_ACCURACY = "test/loss", "test/accuracy"
TEST_PREFIX = "test/"  # never read by a study's sampler or pruner
LATENCY_SAMPLE_MS = "latency/sample_ms"
LATENCY_P95_MS = "latency/p95_sample_ms"
LATENCY_REALTIME = "latency/realtime_factor"
# The event-driven exact engine (snnstudy.model.event.EventSCNN) at batch 1: what a deployment runs.
LATENCY_EVENT_MS = "latency/event_sample_ms"
LATENCY_EVENT_P95_MS = "latency/event_p95_sample_ms"
# What the event engine's latency is made of (snnstudy.model.synops): effective synaptic operations
# per sample, counted as NeuroBench does, and the median latency per operation.
LATENCY_EVENT_SYNOPS = "latency/event_synops"
LATENCY_EVENT_NS_PER_SYNOP = "latency/event_ns_per_synop"
BEST_PREFIX = "best/"
CONFIRM_PREFIX = "confirm/"  # + val/accuracy_mean, ..._std, test/accuracy_mean, ..._std
CONFIRM_BASELINE_PREFIX = "confirm/baseline/"  # the same figures of the baseline, same seeds and folds
VERDICT_PREFIX = "verdict/"  # + val|test / delta_mean, ci_low, ci_high, detectable

# --- Artifacts ---------------------------------------------------------------------------------
CONFIG_ARTIFACT = "config.yaml"
CLASSES_ARTIFACT = "classes.txt"
SKIPPED_ARTIFACT = "skipped_files.txt"
CHECKPOINT_ARTIFACT = "model.pt"
NETX_ARTIFACT = "model.net"
NIR_ARTIFACT = "model.nir"
CONFUSION_PNG, CONFUSION_CSV = "confusion_matrix.png", "confusion_matrix.csv"
ACCURACY_PNG = "accuracy.png"
LATENCY_ARTIFACT = "latency_ms.txt"
LATENCY_EVENT_ARTIFACT = "latency_event_ms.txt"
MODEL_ARTIFACT = "model"  # the MLflow model: mlflow.pytorch.load_model("runs:/<run id>/model")
TRIALS_CSV = "trials.csv"
PREDICTIONS_CSV = "predictions.csv"  # split, recording, label, prediction: what a verdict pairs
BEST_CONFIG_ARTIFACT = "best_config.yaml"

# --- Optuna user attributes --------------------------------------------------------------------
RUN_ID_ATTR = "mlflow_run_id"  # a trial's child run
PARENT_RUN_ATTR = "mlflow_parent_run_id"  # a study's parent run
ERROR_ATTR = "error"
WORKER_ATTR = "worker"
FINGERPRINT_ATTR = "config_fingerprint"
DUPLICATE_ATTR = "duplicate_of"  # the earlier trial whose result a repeated config reuses
BASELINE_ATTR = "baseline"
INTERRUPTED_ATTR = "interrupted"  # a trial stopped by Ctrl-C / SIGTERM (re-queued, not counted)
RETRY_OF_ATTR = "retry_of"  # the interrupted trial a queued trial re-runs
SLURM_JOB_ATTR = "slurm_job"  # the SLURM task (ARRAY_TASK) that ran a trial (sweep.launcher=slurm)
SLURM_JOBS_ATTR = "slurm_jobs"  # study: every SLURM task submitted for it, so a later invocation finds them
SLURM_SUBMITTED_ATTR = "slurm_submitted_at"  # study: when its first jobs were submitted (epoch seconds)
INVOCATIONS_ATTR = "invocations"  # study: how many study commands have started (seeds each one)
SPACE_ATTR = "search_space"  # the study's stored search space, checked on resume
OBJECTIVES_ATTR = "objectives"
FOLDS_ATTR = "subject_folds"  # study: its subject folds, checked on resume
FOLD_VALUES_ATTR = "fold_values"  # trial: its objective on each fold, before pooling


def duplicate_note(trial) -> str:
    """" (= trial N, not re-run)" for a trial that reused an earlier result, else ""."""
    twin = trial.user_attrs.get(DUPLICATE_ATTR)
    return "" if twin is None else f" (= trial {twin}, not re-run)"


def trial_label(trial) -> str:
    """A trial's state as tables show it: baseline, interrupted, repeats."""
    state = trial.state.name.lower()
    if trial.user_attrs.get(BASELINE_ATTR):
        state += " (baseline)"
    if trial.user_attrs.get(INTERRUPTED_ATTR):
        state += " (interrupted, re-run)"
    return state + duplicate_note(trial)


def confirm_metric(split: str, stat: str, metric: str = "accuracy", baseline: bool = False) -> str:
    """``confirm/val/accuracy_mean`` and its siblings (``confirm/baseline/...`` for the baseline)."""
    return f"{CONFIRM_BASELINE_PREFIX if baseline else CONFIRM_PREFIX}{split}/{metric}_{stat}"


def verdict_metric(split: str, stat: str) -> str:
    """``verdict/val/delta_mean``, ``verdict/val/ci_low``, ... (accuracy differences, 0..1)."""
    return f"{VERDICT_PREFIX}{split}/{stat}"


def recording_key(subject: int, label: int, trial: int) -> str:
    """One recording's name in predictions.csv, the same in every run that scores it."""
    return f"s{subject}-c{label}-t{trial}"


def confirm_text(metrics, split: str, baseline: bool = False) -> str:
    """``confirm/<split>/accuracy`` as "mean ± std%" (or "-" when not recorded)."""
    mean = metrics.get(confirm_metric(split, "mean", baseline=baseline))
    std = metrics.get(confirm_metric(split, "std", baseline=baseline))
    return "-" if mean is None else f"{100 * mean:.1f} ± {100 * (std or 0):.1f}%"


def default_tracking_uri() -> str:
    """The tracking store a command reads unless told another: ``mlflow.db`` in the working folder,
    where a run writes it by default (conf/tracking/mlflow.yaml)."""
    return f"sqlite:///{Path.cwd()}/mlflow.db"
