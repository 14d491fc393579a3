"""``python -m snnstudy +sweep=NAME``: open or resume the study, run the workers (local or SLURM), confirm the best against the baseline, and report."""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import optuna
from optuna.trial import TrialState

from snnstudy import confirm as confirmation
from snnstudy import launch, tracking
from snnstudy.data import validates
from snnstudy.errors import (
    ConfigError,
    StopError,
    StoreFault,
    store_fault,
)
from snnstudy.records import (
    ERROR_ATTR,
    WORKER_ATTR,
)
from snnstudy.space import flat_params, parse_space

from .resume import _base_overrides, _lock_path, _open_study, study_name
from .search import check_sweep, objectives, study_folds, validate_space
from .signals import _quiet_signals, _stop_on_signals
from .storage import STORE_FAULT_STATUS, check_storage, counted, fault_line
from .summary import _completed, _confirmed_lines, report
from .workers import (
    WorkerSpec,
    _close_orphans,
    _end_abandoned,
    _requeue,
    _worker_main,
    slurm_job,
    worker_loop,
)

log = logging.getLogger(__name__)


@dataclass
class _Plan:
    """A study's settings, checked before any trial starts."""

    sweep: dict
    name: str
    objectives: list
    space: dict
    folds: list | None
    fold_key: str
    slurm: object
    base: list[str]


def _plan(cfg) -> _Plan:
    """Every check of the sweep and its space, each option composed and validated."""
    from omegaconf import OmegaConf

    sweep = OmegaConf.to_container(cfg.sweep, resolve=True)
    check_sweep(sweep, int(cfg.train.epochs))
    name = study_name(cfg, sweep)
    objs = objectives(sweep)
    space = parse_space(sweep.get("params") or {})
    if not space:
        raise ConfigError("sweep.params", {}, f"sweep {name} searches nothing; name at least one key")
    folds, fold_key = study_folds(cfg, sweep)
    if any(m.startswith("val/") for m, _ in objs) and not (folds or validates(cfg.data)):
        raise ConfigError("data.val_subjects", list(cfg.data.get("val_subjects") or []),
                          f"the objective {objs[0][0]} needs a validation split: name training subjects to hold out")
    slurm = launch.check_launcher(sweep, str(cfg.tracking.uri))
    base = _base_overrides(cfg) + (launch.job_overrides(slurm) if slurm else [])
    log.info("study %s: checking the search space (%d parameter(s), each option composed and validated)",
             name, len(space))
    validate_space(space, base)
    return _Plan(sweep, name, objs, space, folds, fold_key, slurm, base)


def _n_workers(plan: _Plan) -> int:
    n_workers = int(plan.sweep["n_workers"])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if n_workers > cores and not plan.sweep.get("oversubscribe") and not plan.slurm:
        log.warning("sweep.n_workers=%d on %d core(s): starting %d worker(s) (each trains with a model and its "
                    "data in memory; set sweep.oversubscribe=true to start them all)", n_workers, cores, cores)
        n_workers = plan.sweep["n_workers"] = cores
    return n_workers


def _spec(cfg, plan: _Plan, parent: str, invocation: int, out: Path, lock: Path, tracking_cfg: dict,
          n_workers: int) -> WorkerSpec:
    threads = None if cfg.train.get("num_threads") else max(1, (os.cpu_count() or 1) // n_workers)
    if plan.slurm:
        threads = plan.slurm.cpus_per_task
    sweep = plan.sweep
    return WorkerSpec(
        study_name=plan.name, storage=sweep["storage"], params=flat_params(sweep["params"]),
        base_overrides=plan.base, objectives=plan.objectives, n_trials=int(sweep["n_trials"]),
        timeout_s=sweep.get("timeout_s"), sweep=sweep, epochs=int(cfg.train.epochs), parent_run_id=parent,
        tracking=tracking_cfg, output_dir=str(out), lock_path=str(lock), invocation=invocation, threads=threads,
        folds=plan.folds, fold_key=plan.fold_key,
    )


def _search_and_confirm(study, spec: WorkerSpec, plan: _Plan, cfg, out: Path, lock: Path, n_workers: int, c):
    """The workers (here or as SLURM jobs) until the study is done, then the confirmation; None
    when the jobs run on without us (``sweep.slurm.wait=false``). Ctrl-C and store faults end
    with every running trial queued again."""
    _stop_on_signals()
    hooks = launch.Hooks(job=slurm_job, counted=counted, requeue=_requeue, quiet=_quiet_signals)
    cluster = launch.SlurmLauncher(plan.slurm, out, plan.name, hooks) if plan.slurm else None
    try:
        if cluster is not None:
            if not cluster.run(study, spec, n_workers):
                return None, False  # sweep.slurm.wait=false: the jobs run on; the same command collects them
        elif n_workers <= 1:
            worker_loop(spec)
        else:
            _run_workers(spec, n_workers)
        check_storage(spec)
        if not _completed(study):
            return None, True
        # one invocation confirms; another that finishes meanwhile waits here and then reuses its runs
        with tracking.file_lock(lock.with_suffix(".confirm.lock")):
            return confirmation.confirm(study, spec, int(plan.sweep.get("confirm_seeds") or 0),
                                        int(plan.sweep.get("confirm_top_k") or 1), int(cfg.train.seed),
                                        run_many=cluster.map if cluster else None), True
    except KeyboardInterrupt:
        _quiet_signals()
        _interrupted(study, spec, c)
        raise SystemExit(130) from None
    except Exception as exc:
        if not store_fault(exc):
            raise
        _quiet_signals()
        _stopped_on_fault(study, spec, c)
        raise StoreFault(fault_line(exc, spec)) from None


def _finish(study, plan: _Plan, best, parent: str, tracking_cfg: dict, out: Path, c) -> None:
    """The confirmed best registered (when asked), the parent run ended, the report and summary."""
    name, sweep = plan.name, plan.sweep
    if sweep.get("register_model") and best and best.get("run_ids"):
        version = tracking.register_model(tracking_cfg["uri"], best["run_ids"][0], str(sweep["register_model"]))
        log.info("study %s: the confirmed best (run %s) is model %s version %s", name, best["run_ids"][0],
                 sweep["register_model"], version)
    _stop_if_all_failed(study, c, parent)
    c.set_terminated(parent, "FINISHED")
    report(study, parent, tracking_cfg, plan.objectives, best)
    figures = [f"verdict: {best['text']}"] if best else ["verdict: none (no trial completed)"]
    figures.append(f"trials: {len(study.trials)}" + (f", each on {len(plan.folds)} subject folds" if plan.folds else ""))
    if best and best["metrics"]:
        figures += _confirmed_lines(best)
    exp = tracking.experiment_id(c, tracking_cfg["experiment"], tracking_cfg.get("artifact_root"))
    print("\n".join(tracking.summary_lines(f"study {name} done (selected on validation; test reported once)",
                                           figures, out, parent, tracking_cfg["uri"], exp)))


def optimize(cfg) -> optuna.Study:
    """`python -m snnstudy +sweep=NAME`: check everything, create or resume the study, run its
    workers, confirm the best against the baseline, save it as a config and report."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    plan = _plan(cfg)
    tracking_cfg = OmegaConf.to_container(cfg.tracking, resolve=True)
    lock = _lock_path(cfg, plan.name)
    with tracking.file_lock(lock):
        study, parent, invocation = _open_study(plan.name, plan.sweep, plan.space, plan.objectives, plan.base, cfg,
                                                tracking_cfg, plan.folds)
    out = Path(HydraConfig.get().runtime.output_dir)
    before, _ = counted(study)
    n_workers = _n_workers(plan)
    log.info("study %s: %d/%d trials so far, storage %s, %d worker(s); MLflow parent run %s",
             plan.name, before, plan.sweep["n_trials"], tracking.redact(plan.sweep["storage"]), n_workers, parent)
    if plan.folds:
        log.info("study %s: %d subject folds %s: a trial trains one model per fold, validated on the fold's "
                 "subjects; the test subjects are in none", plan.name, len(plan.folds), plan.folds)
    spec = _spec(cfg, plan, parent, invocation, out, lock, tracking_cfg, n_workers)
    c = tracking.client(tracking_cfg["uri"])
    best, waited = _search_and_confirm(study, spec, plan, cfg, out, lock, n_workers, c)
    if waited:
        _finish(study, plan, best, parent, tracking_cfg, out, c)
    return study


def _stop_if_all_failed(study: optuna.Study, c, parent: str) -> None:
    """A study whose every trial failed has no answer: its parent run is FAILED, and the command
    stops with the first error instead of printing "done"."""
    trials = study.get_trials(deepcopy=False)
    if not trials or any(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in trials):
        return
    failed = [t for t in trials if t.state == TrialState.FAIL and ERROR_ATTR in t.user_attrs]
    if not failed:
        return
    with contextlib.suppress(Exception):
        c.set_terminated(parent, "FAILED")
    first = failed[0]
    raise StopError(f"study {study.study_name}: every trial failed ({len(failed)}); trial {first.number}: "
                    f"{first.user_attrs[ERROR_ATTR].splitlines()[0][:300]}")


def _interrupted(study: optuna.Study, spec: WorkerSpec, c) -> None:
    """After a stop request: no trial left RUNNING, no run left RUNNING, one line on resuming."""
    log.info("workers stopped; closing the records")
    mine = {tracking.process_label(p) for p in spec.extra.get("pids", [])} | {tracking.process_label()}
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if t.user_attrs.get(WORKER_ATTR) in mine or WORKER_ATTR not in t.user_attrs:
            with contextlib.suppress(Exception):
                trial = optuna.Trial(study, t._trial_id)
                _requeue(study, trial)
    _close_orphans(study, spec.tracking)
    _end_abandoned(c, spec, mine, "stopped by Ctrl-C or SIGTERM; the trial is re-run on resume")
    try:
        tracking.with_retry(lambda: c.set_terminated(spec.parent_run_id, "KILLED"))
    except Exception as exc:
        log.warning("could not end the parent MLflow run %s: %s", spec.parent_run_id, tracking.redact(exc))
    queued = sum(1 for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
    print(f"study {spec.study_name} interrupted; {queued} trial(s) queued to re-run with their params. "
          f"Run the same command again to resume.", flush=True)


def _stopped_on_fault(study: optuna.Study, spec: WorkerSpec, c) -> None:
    """After a store fault: what can still be written is closed (the workers re-queued their own
    trials); what cannot is left for the resume, quietly: the one line that follows says why."""
    mine = {tracking.process_label(p) for p in spec.extra.get("pids", [])} | {tracking.process_label()}
    with contextlib.suppress(Exception):
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            if t.user_attrs.get(WORKER_ATTR) in mine:
                _requeue(study, optuna.Trial(study, t._trial_id))
    with contextlib.suppress(Exception):
        for run_id in tracking.end_abandoned_runs(c, spec.parent_run_id, mine, "stopped by a store fault"):
            log.info("MLflow run %s ended as KILLED", run_id)
    with contextlib.suppress(Exception):
        c.set_terminated(spec.parent_run_id, "FAILED")


#: Seconds a worker gets to close its own trial after a stop request. A worker busy inside a long
#: kernel call may not get there; it is killed, and the main process closes its trial and run.
STOP_GRACE_S = 5


def _run_workers(spec: WorkerSpec, n_workers: int) -> None:
    """K spawned workers; one that dies is replaced (its trial is retried via heartbeats). A stop
    request is passed on to the workers, which fail and re-queue their trials themselves."""
    ctx = mp.get_context("spawn")
    pids: list[int] = spec.extra.setdefault("pids", [])
    faults = ctx.Queue()

    def start(i):
        s = WorkerSpec(**{**spec.__dict__, "worker": i, "extra": {"parent_pid": os.getpid()}})
        p = ctx.Process(target=_worker_main, args=(s, faults), name=f"snnstudy-worker-{i}")
        p.start()
        pids.append(p.pid)
        return p

    log.info("starting %d worker processes (each imports torch and loads the data before its first trial; "
             "their lines follow)", n_workers)
    procs = {i: start(i) for i in range(n_workers)}
    restarts = 0
    try:
        while procs:
            time.sleep(0.5)
            for i, p in list(procs.items()):
                if p.is_alive():
                    continue
                p.join()
                del procs[i]
                if p.exitcode == STORE_FAULT_STATUS:  # the others would meet the same fault: stop them
                    line = "a worker stopped on a store fault"
                    with contextlib.suppress(Exception):
                        line = faults.get(timeout=5)
                    raise StoreFault(line)
                if p.exitcode != 0:
                    _end_abandoned(tracking.client(spec.tracking["uri"]), spec, {tracking.process_label(p.pid)},
                                   f"worker died (exit code {p.exitcode}); the trial is re-run")
                if p.exitcode != 0 and restarts < 2 * n_workers:
                    log.warning("worker %d died (exit code %s); starting a replacement", i, p.exitcode)
                    restarts += 1
                    procs[n_workers + restarts] = start(n_workers + restarts)
    except (KeyboardInterrupt, StoreFault):
        _quiet_signals()
        log.info("stopping %d worker(s)", len(procs))
        for p in procs.values():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in procs.values():
            p.join(max(0.1, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()
        raise
