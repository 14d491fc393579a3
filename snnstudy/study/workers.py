"""A worker's loop: ask one trial, compose and train it (every fold), tell it; a failed or interrupted trial is re-queued with its params; the SLURM job's body."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import optuna
from optuna.trial import TrialState

from snnstudy import confirm as confirmation
from snnstudy import launch, tracking
from snnstudy.compose import compose, fingerprint
from snnstudy.errors import (
    StoreFault,
    store_fault,
)
from snnstudy.records import (
    BASELINE_ATTR,
    BASELINE_TAG,
    DUPLICATE_ATTR,
    ERROR_ATTR,
    FINGERPRINT_ATTR,
    FOLD_TAG,
    FOLD_VALUES_ATTR,
    INTERRUPTED_ATTR,
    KIND_TAG,
    RETRY_OF_ATTR,
    RUN_ID_ATTR,
    SLURM_JOB_ATTR,
    STUDY_TAG,
    TRIAL_TAG,
    WORKER_ATTR,
)
from snnstudy.space import Param, parse_space

from .search import _NOT_FINGERPRINTED, make_pruner, make_sampler
from .signals import _die_with_parent, _quiet_signals, _raise_interrupted, _stop_on_signals
from .storage import (
    STORE_FAULT_STATUS,
    _beats,
    _Heartbeat,
    check_files,
    counted,
    fail_stale,
    fault_line,
    make_storage,
)

log = logging.getLogger(__name__)


class Pruned(optuna.TrialPruned, tracking.StoppedEarly):
    """Raised inside a trial's training loop when the pruner stops it."""


# --------------------------------------------------------------------------------------------
# Workers
# --------------------------------------------------------------------------------------------


@dataclass
class WorkerSpec:
    """Everything a (spawned) worker needs: plain data, picklable."""

    study_name: str
    storage: str
    params: dict[str, str]
    base_overrides: list[str]
    objectives: list[tuple[str, str]]
    n_trials: int
    timeout_s: float | None
    sweep: dict
    epochs: int
    parent_run_id: str
    tracking: dict
    output_dir: str
    lock_path: str
    worker: int = 0
    invocation: int = 0
    threads: int | None = None
    folds: list[list[int]] | None = None  # subject folds (None: the configured validation split)
    fold_key: str = "data.val_subjects"
    extra: dict = field(default_factory=dict)


def _end_abandoned(c, spec: WorkerSpec, stopped: set[str], why: str) -> None:
    """The runs no trial points to yet (or whose own clean-up was cut short) are ended too.
    ``c``: the tracking client, or None to open one here (its failure is then reported the same way)."""
    try:
        if c is None:
            c = tracking.client(spec.tracking["uri"])
        for run_id in tracking.end_abandoned_runs(c, spec.parent_run_id, stopped, why):
            log.info("MLflow run %s was left running by a stopped process: ended as KILLED", run_id)
    except Exception as exc:  # the store is unreachable: say so, the trials themselves are safe
        log.warning("could not close the abandoned MLflow runs: %s", tracking.redact(exc))


def _close_orphans(study: optuna.Study, tracking_cfg: Mapping) -> None:
    """Mark the MLflow runs of trials whose worker died (failed by heartbeat) as KILLED."""
    c = None
    for t in study.get_trials(deepcopy=False, states=(TrialState.FAIL,)):
        run_id = t.user_attrs.get(RUN_ID_ATTR)
        if not run_id or ERROR_ATTR in t.user_attrs:
            continue
        c = c or tracking.client(tracking_cfg["uri"])
        with contextlib.suppress(Exception):
            if c.get_run(run_id).info.status == "RUNNING":
                tracking.end_killed(c, run_id, "worker died or was interrupted; the trial is re-run")


def _trial_value(result: dict, metric: str) -> float:
    """The objective of a finished run: its last epoch's value (val/*), or a final figure."""
    history = result.get("history") or []
    value = history[-1].get(metric) if history and metric in history[-1] else result.get(metric)
    if value is None:
        raise KeyError(f"sweep.objectives: the run has no metric {metric!r}")
    return float(value)


def pooled_value(results: Sequence[dict], metric: str) -> float:
    """One objective over a trial's folds: a validation metric weighted by each fold's recordings
    (so val/accuracy is the accuracy over every recording of every fold), any other the mean."""
    vals = [_trial_value(r, metric) for r in results]
    if len(vals) == 1:
        return vals[0]
    sizes = [len((r.get("predictions") or {}).get("val", ())) for r in results]
    if metric.startswith("val/") and all(sizes):
        return float(sum(v * n for v, n in zip(vals, sizes, strict=True)) / sum(sizes))
    return float(np.mean(vals))


def _run_trial(spec: WorkerSpec, space: dict[str, Param], study: optuna.Study, trial: optuna.Trial):
    from snnstudy.job import run

    sampled = [f"{p.key}={p.suggest(trial)}" for p in space.values()]
    cfg = compose([*spec.base_overrides, *sampled])
    primary = spec.objectives[0][0]
    prune = len(spec.objectives) == 1
    fp = fingerprint(cfg, _NOT_FINGERPRINTED)
    trial.set_user_attr(FINGERPRINT_ATTR, fp)
    twin = _finished_twin(study, trial.number, fp)
    if twin is not None:  # samplers repeat points of small discrete spaces: do not train again
        trial.set_user_attr(DUPLICATE_ATTR, twin.number)
        if twin.state == TrialState.PRUNED:
            raise Pruned(f"same config as trial {twin.number}, which was pruned")
        log.info("trial %d: same config as trial %d, its result reused (no training)", trial.number, twin.number)
        return list(twin.values)

    def on_epoch(epoch, metrics):  # the first fold's: the pruner compares trials on it
        if prune and primary in metrics:
            trial.report(float(metrics[primary]), epoch)
            if trial.should_prune():
                raise Pruned(f"pruned at epoch {epoch} ({primary}={metrics[primary]:.4f})")

    def on_start(run_id):
        trial.set_user_attr(RUN_ID_ATTR, run_id)

    out = Path(spec.output_dir) / f"trial-{trial.number:04d}"
    tags = {STUDY_TAG: spec.study_name, TRIAL_TAG: str(trial.number), KIND_TAG: "trial"}
    if trial.user_attrs.get(BASELINE_ATTR):
        tags[BASELINE_TAG] = "true"
    name = tracking.trial_run_name(spec.study_name, trial.number)
    if not spec.folds:
        result = run(cfg, output_dir=out, progress=False, on_epoch=on_epoch, parent_run_id=spec.parent_run_id,
                     extra_tags=tags, on_start=on_start, run_name=name)
        return [_trial_value(result, metric) for metric, _ in spec.objectives]
    results = []
    for j, fold in enumerate(spec.folds):  # fold 0 first, pruned epoch by epoch; the others once it survives
        fold_cfg = compose([*spec.base_overrides, *sampled, *confirmation.fold_override(fold, spec.fold_key)])
        results.append(run(fold_cfg, output_dir=out / f"fold-{j}", progress=False,
                           on_epoch=on_epoch if j == 0 else None, parent_run_id=spec.parent_run_id,
                           extra_tags={**tags, FOLD_TAG: str(j)}, on_start=on_start, run_name=f"{name} fold {j}"))
        log.info("trial %d fold %d/%d: %s %.4f", trial.number, j + 1, len(spec.folds), primary,
                 _trial_value(results[-1], primary))
    trial.set_user_attr(FOLD_VALUES_ATTR, [_trial_value(r, primary) for r in results])
    return [pooled_value(results, metric) for metric, _ in spec.objectives]


def _finished_twin(study: optuna.Study, number: int, fp: str):
    """An earlier finished trial (complete first, else pruned) of the same config, or None."""
    twins = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
             if t.number != number and t.user_attrs.get(FINGERPRINT_ATTR) == fp]
    twins.sort(key=lambda t: (t.state != TrialState.COMPLETE, t.number))
    return twins[0] if twins else None


def _requeue(study: optuna.Study, trial: optuna.Trial) -> None:
    """Fail an interrupted trial now and queue a re-run with its params (and baseline mark)."""
    trial.set_user_attr(INTERRUPTED_ATTR, True)
    # a queued trial (the baseline, a re-run) stopped before it drew its params still has them fixed
    params = trial.params or study._storage.get_trial(trial._trial_id).system_attrs.get("fixed_params")
    study.tell(trial, state=TrialState.FAIL)
    if params:  # (a trial with none drawn yet does not count towards n_trials: another is asked instead)
        attrs = {RETRY_OF_ATTR: trial.number}
        if trial.user_attrs.get(BASELINE_ATTR):
            attrs[BASELINE_ATTR] = True
        study.enqueue_trial(params, user_attrs=attrs)


def worker_loop(spec: WorkerSpec) -> int:
    """Ask, run and tell trials until the study has n_trials (or the timeout passes)."""
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][worker %(process)d] %(message)s")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if spec.threads:  # K workers on the cores: torch and the kernels' OpenMP runtime both follow
        os.environ["OMP_NUM_THREADS"] = str(spec.threads)
        import torch

        torch.set_num_threads(spec.threads)
    space = parse_space(spec.params)
    storage = make_storage(spec.storage, *_beats(spec.sweep))
    study = optuna.load_study(study_name=spec.study_name, storage=storage,
                              sampler=make_sampler(spec.sweep, space, spec.worker, spec.invocation),
                              pruner=make_pruner(spec.sweep, spec.epochs, len(spec.objectives)))
    start, done = time.monotonic(), 0
    parent = spec.extra.get("parent_pid")
    while True:
        check_files(spec)
        if parent is not None and os.getppid() != parent:
            log.warning("the study's main process (pid %s) is gone: this worker starts no new trial", parent)
            return done
        with tracking.file_lock(spec.lock_path):
            fail_stale(study)
            n, running = counted(study)
            timed_out = spec.timeout_s is not None and time.monotonic() - start > spec.timeout_s
            used_up = (isinstance(study.sampler, optuna.samplers.GridSampler) and study.sampler.is_exhausted(study)
                       and not study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))  # no re-run queued
            trial = study.ask() if n < spec.n_trials and not timed_out and not used_up else None
        _close_orphans(study, spec.tracking)
        if trial is None:
            if used_up and n < spec.n_trials and not running:
                log.info("the grid's %d points are all tried: the study ends at %d trials", n, n)
            if running and not timed_out:  # maybe a dead worker's trial: wait for its retry
                time.sleep(5)
                continue
            return done
        state, values = TrialState.COMPLETE, None
        trial.set_user_attr(WORKER_ATTR, tracking.process_label())
        if spec.extra.get("slurm_job"):
            trial.set_user_attr(SLURM_JOB_ATTR, spec.extra["slurm_job"])
        with _Heartbeat(storage, trial._trial_id, _beats(spec.sweep)[0]):
            try:
                values = _run_trial(spec, space, study, trial)
            except optuna.TrialPruned:
                state = TrialState.PRUNED
            except KeyboardInterrupt:
                _quiet_signals()
                _requeue(study, trial)
                log.info("trial %d interrupted: failed now, queued to re-run with its params", trial.number)
                # a stop can land inside a run's creation (the server made it, its reply never came
                # back), where the run's own clean-up cannot follow; nor can anyone else's for a
                # SLURM task on another node: this worker ends its runs still RUNNING itself
                _end_abandoned(None, spec, {tracking.process_label()},
                               "stopped while its run was being created or ended; the trial is re-run")
                raise
            except Exception as exc:  # the study goes on; the error is kept with the trial
                if store_fault(exc):  # not the trial's fault: it is queued again and the study stops
                    _quiet_signals()
                    with contextlib.suppress(Exception):
                        _requeue(study, trial)
                    raise StoreFault(fault_line(exc, spec)) from None
                state = TrialState.FAIL
                text = tracking.redact(f"{type(exc).__name__}: {exc}")
                trial.set_user_attr(ERROR_ATTR, text[:4000])
                log.warning("trial %d failed: %s", trial.number, text)
        study.tell(trial, values, state=state)
        log.info("trial %d %s %s", trial.number, state.name.lower(), values or "")
        done += 1


def slurm_job(spec: WorkerSpec) -> int:
    """A SLURM job's body (``sweep.launcher=slurm``): the worker loop. SIGTERM (scancel, the time
    limit) and SIGUSR2 (submitit's warning ``signal_delay_s`` before the limit, or a preemption)
    fail the running trial as interrupted, queue it again with its params, and end the job."""
    logging.getLogger("submitit").setLevel(logging.ERROR)
    spec.extra = {**spec.extra, "slurm_job": launch.this_job()}
    _stop_on_signals()
    signal.signal(signal.SIGUSR2, _raise_interrupted)
    try:
        return worker_loop(spec)
    except KeyboardInterrupt as exc:
        why = exc.args[0] if exc.args else "a signal"
        log.info("SLURM job %s stopped by %s; its trial is queued to re-run", spec.extra["slurm_job"], why)
        return -1


def _worker_main(spec: WorkerSpec, faults=None) -> None:
    """A spawned worker: a stop request ends it quietly with status 130 (no traceback); a store
    fault with one line (sent to the main process on ``faults``) and status 3."""
    _stop_on_signals()
    _die_with_parent(int(spec.extra.get("parent_pid", os.getppid())))
    try:
        worker_loop(spec)
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    except Exception as exc:
        if not store_fault(exc):
            raise
        line = fault_line(exc, spec)
        log.error("%s", line)
        if faults is not None:
            with contextlib.suppress(Exception):
                faults.put(line)
        raise SystemExit(STORE_FAULT_STATUS) from None
