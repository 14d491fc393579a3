"""Studies: Optuna searches over Hydra-composed configs, recorded as MLflow parent + child runs.

Why our own loop (and not hydra-optuna-sweeper): it pins optuna < 3, waits for the slowest trial
of each batch, cannot prune and loses its counts on resume. Here each worker asks for one trial
at a time, composes its config with Hydra's compose API, trains it (reporting the validation
objective every epoch to the pruner) and tells the result. The study lives in an Optuna RDB
storage (sqlite by default, PostgreSQL to scale out), so running the same command again resumes
it, and several workers, invocations or machines cooperate on it. Heartbeats let a killed
worker's trial be failed and re-run with the same parameters.

What a study answers, and how it stays honest:
- trials are chosen and pruned on ``val/*`` only (the validation subjects of the training part);
  a ``test/*`` objective is refused;
- trial 0 is the composed default configuration (the baseline), so the best is never below it;
- epochs are the budget of a successive-halving (Hyperband) pruner between ``sweep.min_epochs``
  and ``sweep.max_epochs``;
- with ``sweep.cv_folds``, the training subjects are cut into folds and each trial trains one
  model per fold; its objective pools the validation recordings of every fold (the pruner reads
  the first fold, epoch by epoch);
- the best trials and the baseline are re-trained with the same ``sweep.confirm_seeds`` new seeds
  on the same folds, and the paired differences decide the verdict (snnstudy.confirm): it leads
  the summary, and the config it keeps is saved.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import signal
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import optuna
from optuna.trial import TrialState

from snnstudy import confirm as confirmation
from snnstudy import launch, tracking, verdict
from snnstudy.compose import command_overrides, compose, fingerprint
from snnstudy.errors import (
    ConfigError,
    StopError,
    StorageError,
    StoreFault,
    first_line,
    root_cause_line,
    store_fault,
)
from snnstudy.records import (
    ARM_TAG,
    BASELINE_ATTR,
    BASELINE_TAG,
    BEST_PREFIX,
    DUPLICATE_ATTR,
    ERROR_ATTR,
    FINGERPRINT_ATTR,
    FOLD_TAG,
    FOLD_VALUES_ATTR,
    FOLDS_ATTR,
    INTERRUPTED_ATTR,
    INVOCATIONS_ATTR,
    KIND_TAG,
    OBJECTIVES_ATTR,
    PARENT_RUN_ATTR,
    RETRY_OF_ATTR,
    RUN_ID_ATTR,
    SLURM_JOB_ATTR,
    SPACE_ATTR,
    STUDY_TAG,
    TEST_PREFIX,
    TRIAL_TAG,
    TRIALS_CSV,
    WORKER_ATTR,
    confirm_text,
    trial_label,
)
from snnstudy.registry import Registry
from snnstudy.space import Param, default_point, describe, differences, flat_params, format_value, parse_space

log = logging.getLogger(__name__)

# Heartbeats, fail_stale_trials and the matplotlib plots are "experimental" in Optuna 5: we
# rely on them knowingly, so their warnings are noise in every worker's log.
warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
# We beat the heartbeat ourselves around ask/tell (see _Heartbeat), which Optuna cannot see.
warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used with Study.optimize")

HEARTBEAT_S = 10
GRACE_S = 30
#: Keys that do not change what a trial computes: where it is recorded, the study's own settings.
_NOT_FINGERPRINTED = ("tracking", "cache_dir", "sweep")

SAMPLERS: Registry = Registry("sampler", "sweep.sampler")
PRUNERS: Registry = Registry("pruner", "sweep.pruner")


class Pruned(optuna.TrialPruned, tracking.StoppedEarly):
    """Raised inside a trial's training loop when the pruner stops it."""


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or Ctrl-C) asked this process to stop: the running trial is failed and re-queued."""


# --------------------------------------------------------------------------------------------
# Samplers and pruners: one factory each, registered by name
# --------------------------------------------------------------------------------------------


@SAMPLERS.register("tpe")
def _tpe(space, seed):
    return optuna.samplers.TPESampler(seed=seed)


@SAMPLERS.register("random")
def _random(space, seed):
    return optuna.samplers.RandomSampler(seed=seed)


class _AskTellGrid(optuna.samplers.GridSampler):
    """Optuna's grid sampler calls ``study.stop()`` once the grid is used up, which only works
    inside ``study.optimize``. Our ask/tell loop asks ``is_exhausted`` before each ask instead.
    With several workers, each shuffles the grid with the study's own seed (make_sampler), so a
    grid id names the same point in all of them, and each takes the first point nobody has: a
    point already queued with fixed params (the baseline) counts as taken."""

    def after_trial(self, study, trial, state, values) -> None:
        pass

    def _get_unvisited_grid_ids(self, study) -> list[int]:
        taken = set()
        for t in study._storage.get_all_trials(study._study_id, deepcopy=False):
            fixed = t.system_attrs.get("fixed_params")
            if fixed and "grid_id" not in t.system_attrs:
                taken.add(tuple(fixed.get(name) for name in self._param_names))
        return [i for i in super()._get_unvisited_grid_ids(study) if tuple(self._all_grids[i]) not in taken]

    def before_trial(self, study, trial) -> None:
        if "grid_id" in trial.system_attrs or "fixed_params" in trial.system_attrs:
            return  # a queued trial (the baseline, a re-run) keeps its own params
        free = self._get_unvisited_grid_ids(study) or list(range(len(self._all_grids)))
        study._storage.set_trial_system_attr(trial._trial_id, "search_space", self._search_space)
        study._storage.set_trial_system_attr(trial._trial_id, "grid_id", min(free))


@SAMPLERS.register("grid")
def _grid(space, seed):
    return _AskTellGrid({k: p.grid() for k, p in space.items()}, seed=seed)


@SAMPLERS.register("cmaes")
def _cmaes(space, seed):
    return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)


@SAMPLERS.register("nsga2")
def _nsga2(space, seed):
    return optuna.samplers.NSGAIISampler(seed=seed)


def sampler_seed(seed: int | None, invocation: int, worker: int) -> int | None:
    """Each worker of each invocation draws its own points: the same command from scratch gives
    the same trials, while a resumed or concurrently started invocation explores new ones."""
    if seed is None:
        return None
    return int(np.random.SeedSequence([int(seed), int(invocation), int(worker)]).generate_state(1)[0])


def make_sampler(sweep: Mapping, space: Mapping[str, Param], worker: int, invocation: int = 0):
    if sweep["sampler"] == "grid":  # one order of the grid for every worker and invocation
        return SAMPLERS.get("grid")(space, sweep.get("seed"))
    return SAMPLERS.get(sweep["sampler"])(space, sampler_seed(sweep.get("seed"), invocation, worker))


@PRUNERS.register("none")
def _no_pruner(sweep, epochs):
    return optuna.pruners.NopPruner()


@PRUNERS.register("median")
def _median(sweep, epochs):
    return optuna.pruners.MedianPruner(n_startup_trials=int(sweep.get("pruner_startup_trials", 3)),
                                       n_warmup_steps=int(sweep.get("min_epochs") or 1))


@PRUNERS.register("successive_halving")
def _successive_halving(sweep, epochs):
    """One bracket of successive halving over epochs: every trial gets min_epochs, the best third
    of those that reached a rung go on to reduction_factor times as many, up to train.epochs."""
    return optuna.pruners.SuccessiveHalvingPruner(min_resource=int(sweep.get("min_epochs") or 1),
                                                  reduction_factor=int(sweep.get("reduction_factor") or 3))


@PRUNERS.register("hyperband")
def _hyperband(sweep, epochs):
    """Successive halving over epochs: every trial gets min_epochs, a third of them 3x that, ..."""
    return optuna.pruners.HyperbandPruner(min_resource=int(sweep.get("min_epochs") or 1), max_resource=epochs,
                                          reduction_factor=int(sweep.get("reduction_factor") or 3))


def make_pruner(sweep: Mapping, epochs: int, n_objectives: int):
    pruner = PRUNERS.get(sweep["pruner"])
    if n_objectives > 1:  # Optuna cannot prune multi-objective studies
        return optuna.pruners.NopPruner()
    return pruner(sweep, epochs)


def objectives(sweep: Mapping) -> list[tuple[str, str]]:
    out = []
    for o in sweep["objectives"]:
        metric, d = str(o["metric"]), o.get("direction", "maximize")
        if d not in ("maximize", "minimize"):
            raise ConfigError("sweep.objectives", d, "a direction must be maximize or minimize")
        if metric.startswith(TEST_PREFIX):
            raise ConfigError("sweep.objectives", metric,
                              "a study selects on the validation split, never on test data (test/* "
                              "metrics are recorded once per run, for the report); use val/"
                              + metric[len(TEST_PREFIX):])
        out.append((metric, d))
    if not out:
        raise ConfigError("sweep.objectives", [], "name at least one metric, e.g. val/accuracy")
    return out


def check_sweep(sweep: Mapping, epochs: int) -> None:
    """Every study setting checked before any study, run or data exists."""

    def integer(key, low, allow_none=False):
        v = sweep.get(key)
        if v is None and allow_none:
            return
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ConfigError(f"sweep.{key}", v, f"an integer >= {low}" + (" or null" if allow_none else ""))

    integer("n_trials", 1)
    integer("n_workers", 1)
    integer("confirm_seeds", 0, allow_none=True)
    integer("confirm_top_k", 1, allow_none=True)
    k = sweep.get("cv_folds")
    if k is not None and k != "loso" and (isinstance(k, bool) or not isinstance(k, int) or k < 2):
        raise ConfigError("sweep.cv_folds", k, "an integer >= 2 (subject folds), loso (one fold per training "
                                               "subject), or null (validate on data.val_subjects)")
    integer("min_epochs", 1, allow_none=True)
    integer("max_epochs", 1, allow_none=True)
    t = sweep.get("timeout_s")
    if t is not None and (isinstance(t, bool) or not isinstance(t, int | float) or t <= 0):
        raise ConfigError("sweep.timeout_s", t, "seconds > 0, or null")
    if sweep.get("max_epochs") is not None and int(sweep["max_epochs"]) != epochs:
        raise ConfigError("sweep.max_epochs", sweep["max_epochs"], f"must equal train.epochs ({epochs}), the "
                          "epochs a trial trains at most (leave sweep.max_epochs at its default ${train.epochs})")
    if int(sweep.get("min_epochs") or 1) > epochs:
        raise ConfigError("sweep.min_epochs", sweep["min_epochs"], f"at most train.epochs ({epochs})")
    SAMPLERS.get(sweep["sampler"]), PRUNERS.get(sweep["pruner"])
    objectives(sweep)


def study_folds(cfg, sweep: Mapping) -> tuple[list[list[int]] | None, str]:
    """(the subject folds of ``sweep.cv_folds``, the key that holds a fold out), or (None, key)
    for the configured validation split. The data source names the training subjects; the test
    subjects are never among them."""
    from snnstudy.data import arm_data, training_subjects

    per_arm = cfg.data.get("name") == "per_arm"
    key = f"data.{cfg.arm.name}.val_subjects" if per_arm else "data.val_subjects"
    k = sweep.get("cv_folds")
    if k is None:
        return None, key
    subjects = training_subjects(arm_data(cfg.data, str(cfg.arm.name)))
    n = len(subjects) if k == "loso" else int(k)
    if len(subjects) < 2 or n > len(subjects):
        raise ConfigError("sweep.cv_folds", k, f"at most the number of training subjects ({len(subjects)}: "
                                               f"{subjects}), and there must be two or more")
    return verdict.subject_folds(subjects, n), key


def validate_space(space: Mapping[str, Param], base_overrides: Sequence[str]) -> None:
    """Compose once per categorical option (and once for each range end) so an unknown key or
    option, or a value its schema refuses (``encoding.dt_ms: choice(0, -1)``), fails before any
    trial starts, naming it. A value refused only through another key (a kernel too large for
    the input size, say) may still be valid beside other points of the space, and is left to
    its trial."""
    from snnstudy.validate import validate

    compose(base_overrides)
    for p in space.values():
        values = [format_value(x) for x in (p.choices if p.kind == "categorical" else (p.low, p.high))]
        for value in values:
            try:
                cfg = compose([*base_overrides, f"{p.key}={value}"])
            except Exception as exc:
                raise ValueError(f"sweep.params.{p.key}={value}: {exc}") from exc
            if p.kind != "categorical" and not _exists(cfg, p.key):
                raise ValueError(f"sweep.params.{p.key}: no such key in the config")
            try:
                validate(cfg)
            except ConfigError as exc:
                if exc.key == p.key:
                    raise ConfigError(f"sweep.params.{p.key}", value, exc.allowed) from None


def _exists(cfg, key: str) -> bool:
    from omegaconf import OmegaConf

    return OmegaConf.select(cfg, key, default="__missing__", throw_on_missing=False) != "__missing__"


def baseline_point(space: Mapping[str, Param], base_overrides: Sequence[str]) -> tuple[dict | None, str]:
    """The composed default configuration as a point of the space (group keys by their choice)."""
    from omegaconf import OmegaConf

    cfg = compose(base_overrides, return_hydra_config=True)
    choices = dict(cfg.hydra.runtime.choices)

    def lookup(key):
        if key in choices or key.replace(".", "/") in choices:
            return choices.get(key, choices.get(key.replace(".", "/")))
        v = OmegaConf.select(cfg, key, default=None)
        return OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v

    return default_point(space, lookup)


# --------------------------------------------------------------------------------------------
# Optuna plumbing
# --------------------------------------------------------------------------------------------


def _pool() -> dict:
    """No connection pool for a database server: a worker holds a connection only while it reads
    or writes the study (milliseconds between trials and epochs), so 100 workers stay far below
    PostgreSQL's default max_connections of 100. (Optuna opens two at once when it starts, so a
    pool of one would deadlock it.)"""
    from sqlalchemy.pool import NullPool

    return {"poolclass": NullPool}


def make_storage(url: str, heartbeat_s: int = HEARTBEAT_S, grace_s: int = GRACE_S) -> optuna.storages.BaseStorage:
    """An RDB storage with heartbeats (sqlite, PostgreSQL, MySQL), or ``journal:///PATH``: Optuna's
    journal file, safe for many processes on one host's local disk but without heartbeats (a
    worker killed without a signal leaves its trial RUNNING)."""
    if url.startswith("journal://"):
        path = url[len("journal://"):]
        if not path.startswith("/"):
            raise ConfigError("sweep.storage", url, "journal:///ABSOLUTE/PATH.log (three slashes: a local file)")
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(path))
    return optuna.storages.RDBStorage(
        url,
        engine_kwargs=None if url.startswith("sqlite") else _pool(),
        heartbeat_interval=int(heartbeat_s),
        grace_period=int(grace_s),
        heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=2),
    )


def counted(study: optuna.Study) -> tuple[int, int]:
    """(trials that count towards n_trials, trials still running).

    A trial counts once it completed, was pruned, failed with an error of its own, or is running.
    A trial failed because its worker died or was interrupted (no error attribute) does not
    count: its re-run does.
    """
    n = running = 0
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.RUNNING:
            running += 1
            n += 1
        elif t.state in (TrialState.COMPLETE, TrialState.PRUNED):
            n += 1
        elif t.state == TrialState.FAIL and ERROR_ATTR in t.user_attrs:
            n += 1
    return n, running


def _beats(sweep: Mapping) -> tuple[int, int]:
    return int(sweep.get("heartbeat_s") or HEARTBEAT_S), int(sweep.get("grace_s") or GRACE_S)


class _Heartbeat:
    """Keeps a trial's heartbeat fresh while it trains (ask/tell does not do this itself)."""

    def __init__(self, storage, trial_id: int, interval: int = HEARTBEAT_S):
        self.storage, self.trial_id, self.stop = storage, trial_id, threading.Event()
        self.interval = interval
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self):
        while not self.stop.is_set():
            with contextlib.suppress(Exception):  # a missed beat only shortens the grace
                self.storage.record_heartbeat(self.trial_id)
            self.stop.wait(self.interval)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


class _Stop:
    """A stop request's state. The first request raises in the main thread; should that raise be
    swallowed (a signal landing inside a ``__del__`` or a library's callback is only printed),
    a watchdog raises it again every second until the clean-up has begun."""

    requested = False
    cleaning = False


def _raise_interrupted(signum, frame):
    if _Stop.cleaning:
        return
    if not _Stop.requested:
        _Stop.requested = True
        threading.Thread(target=_insist, args=(signum,), daemon=True).start()
    raise Interrupted(signal.Signals(signum).name)


def _insist(signum):
    import _thread

    while True:
        time.sleep(1.0)
        if _Stop.cleaning:
            return
        _thread.interrupt_main(signum)


def _quiet_signals():
    """Once the clean-up has begun, further stop requests must not cut it short."""
    _Stop.cleaning = True
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def _stop_on_signals():
    import sys

    default = sys.unraisablehook

    def hook(unraisable):  # a stop request swallowed by a __del__ or callback: the watchdog re-raises it
        if unraisable.exc_type is None or not issubclass(unraisable.exc_type, KeyboardInterrupt):
            default(unraisable)

    sys.unraisablehook = hook
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _raise_interrupted)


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
            optuna.storages.fail_stale_trials(study)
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


#: A worker's exit status after a store fault: the main process stops the study instead of
#: starting a replacement that would fail the same way.
STORE_FAULT_STATUS = 3


def fault_line(exc: BaseException, spec) -> str:
    """One line naming the store a fault came from (its URL redacted) and what it said."""
    if isinstance(exc, StoreFault):
        return str(exc)
    try:  # a deleted SQLite file says "attempt to write a readonly database": name the cause
        check_files(spec)
    except StoreFault as gone:
        return str(gone)
    kind = store_fault(exc)
    where = {"optuna": f"the Optuna storage sweep.storage={tracking.redact(spec.storage)}",
             "mlflow": f"the MLflow store tracking.uri={tracking.redact(spec.tracking['uri'])}",
             "disk": f"the disk ({getattr(exc, 'filename', None) or spec.output_dir})"}.get(
                 kind, f"a store of the study (sweep.storage={tracking.redact(spec.storage)}, "
                       f"tracking.uri={tracking.redact(spec.tracking['uri'])})")
    return (f"study {spec.study_name} stopped: {where} failed ({tracking.redact(root_cause_line(exc))[:300]}); "
            "the running trials are queued again; fix the store and run the same command to resume")


def check_files(spec) -> None:
    """The SQLite files of the study's stores still exist. A deleted one reads as an empty store
    through a new connection, while an open connection goes on writing into the deleted file:
    both would end in "done" with the records lost."""
    for key, url, what in (("sweep.storage", spec.storage, "Optuna storage"),
                           ("tracking.uri", spec.tracking["uri"], "MLflow store")):
        if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists():
            raise StoreFault(f"study {spec.study_name} stopped: the {what} {key}={tracking.redact(url)} is gone (its "
                             "file was deleted while the study ran); the records in it are lost")


def check_storage(spec) -> None:
    """The study's stores are still there and its storage still holds the study."""
    check_files(spec)
    url = spec.storage
    try:
        optuna.load_study(study_name=spec.study_name, storage=make_storage(url, *_beats(spec.sweep)))
    except Exception as exc:
        raise StoreFault(f"study {spec.study_name} stopped: the Optuna storage sweep.storage={tracking.redact(url)} "
                         f"cannot be read ({tracking.redact(first_line(exc))[:300]})") from None


def _die_with_parent(parent_pid: int) -> None:
    """A worker whose main process is gone (SIGKILL, OOM) must not go on starting trials: Linux
    sends it SIGTERM then (PR_SET_PDEATHSIG), which fails and re-queues its running trial like a
    Ctrl-C. Elsewhere the worker loop's parent check stops it before its next trial."""
    import ctypes
    import sys

    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # it died before the request took effect
        raise SystemExit(130)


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


# --------------------------------------------------------------------------------------------
# The study command
# --------------------------------------------------------------------------------------------


def _base_overrides(cfg) -> list[str]:
    """The user's overrides, with every interpolation a worker cannot resolve made explicit."""
    return command_overrides({
        "tracking.uri": cfg.tracking.uri,
        "tracking.artifact_root": cfg.tracking.artifact_root,
        "tracking.experiment": cfg.tracking.experiment,
        "cache_dir": cfg.cache_dir,
        "sweep.storage": cfg.sweep.storage,
    })


def study_name(cfg, sweep: Mapping) -> str:
    """The sweep's study name; a smoke study (+debug=smoke) is its own study unless named."""
    from hydra.core.hydra_config import HydraConfig

    name = str(sweep.get("study_name") or sweep["name"])
    named = False
    with contextlib.suppress(ValueError):
        named = any(o.split("=", 1)[0].lstrip("+~") == "sweep.study_name" for o in HydraConfig.get().overrides.task)
    return name if named or "debug" not in cfg else f"{name}-smoke"


def _parent_run(study: optuna.Study, cfg, tracking_cfg) -> str:
    from omegaconf import OmegaConf

    c = tracking.client(tracking_cfg["uri"])
    run_id = study.user_attrs.get(PARENT_RUN_ATTR)
    if run_id:
        with contextlib.suppress(Exception):
            c.update_run(run_id, status="RUNNING")
            return run_id
    exp = tracking.experiment_id(c, tracking_cfg["experiment"], tracking_cfg.get("artifact_root"))
    tags = {STUDY_TAG: study.study_name, ARM_TAG: str(cfg.arm.name), KIND_TAG: "study", **tracking.provenance()}
    run = c.create_run(exp, run_name=study.study_name, tags=tags)
    sweep = {**OmegaConf.to_container(cfg.sweep, resolve=True), "study_name": study.study_name}  # -smoke included
    tracking.log_params(c, run.info.run_id, tracking.flatten({"sweep": sweep}))
    study.set_user_attr(PARENT_RUN_ATTR, run.info.run_id)
    return run.info.run_id


def _lock_path(cfg, name: str) -> Path:
    return Path(str(cfg.cache_dir)).expanduser() / "locks" / f"study-{name}.lock"


def _open_study(name: str, sweep: Mapping, space: Mapping[str, Param], objs, base: Sequence[str], cfg,
                tracking_cfg, folds: list[list[int]] | None = None) -> tuple[optuna.Study, str, int]:
    """Create or resume the study, its parent run and its baseline, once, under a lock, so that
    invocations started together neither crash on a fresh store nor duplicate anything."""
    import sqlalchemy.exc

    try:
        storage = make_storage(sweep["storage"], *_beats(sweep))
        study = optuna.create_study(study_name=name, storage=storage, load_if_exists=True,
                                    directions=[d for _, d in objs])
    except (sqlalchemy.exc.SQLAlchemyError, ImportError, optuna.exceptions.StorageInternalError) as exc:
        raise StorageError(f"sweep.storage={tracking.redact(sweep['storage'])}: cannot open the Optuna "
                           f"storage: {tracking.store_error_text(exc)}"[:2000]) from None
    if list(study.directions) != [optuna.study.StudyDirection[d.upper()] for _, d in objs]:
        raise ConfigError("sweep.study_name", name, "the study exists with other objective directions; "
                          "set sweep.study_name=<new name> to start another")
    stored_space, stored_objs = study.user_attrs.get(SPACE_ATTR), study.user_attrs.get(OBJECTIVES_ATTR)
    current_space, current_objs = describe(space), [m for m, _ in objs]
    if stored_space is not None and stored_space != current_space:
        raise ConfigError("sweep.study_name", name, "the stored study searched another space ("
                          + "; ".join(differences(stored_space, current_space))
                          + "); set sweep.study_name=<new name> to start another")
    if stored_objs is not None and stored_objs != current_objs:
        raise ConfigError("sweep.study_name", name, f"the stored study optimised {stored_objs}, this sweep "
                          f"{current_objs}; set sweep.study_name=<new name> to start another")
    stored_folds = study.user_attrs.get(FOLDS_ATTR, "unset")
    if stored_space is not None and stored_folds != "unset" and stored_folds != folds:
        raise ConfigError("sweep.study_name", name, f"the stored study validated on the subject folds {stored_folds}, "
                          f"this sweep on {folds}; set sweep.study_name=<new name> to start another")
    if stored_space is None:
        study.set_user_attr(SPACE_ATTR, current_space)
        study.set_user_attr(OBJECTIVES_ATTR, current_objs)
        study.set_user_attr(FOLDS_ATTR, folds)
    study.set_metric_names(current_objs)  # optuna-dashboard labels the objectives by their metric
    invocation = int(study.user_attrs.get(INVOCATIONS_ATTR, 0))
    study.set_user_attr(INVOCATIONS_ATTR, invocation + 1)
    parent = _parent_run(study, cfg, tracking_cfg)
    if not any(t.user_attrs.get(BASELINE_ATTR) for t in study.get_trials(deepcopy=False)):
        point, why = baseline_point(space, base)
        if point is None:
            log.warning("study %s: no baseline trial, the default config is not in the space (%s)", name, why)
        else:
            study.enqueue_trial(point, user_attrs={BASELINE_ATTR: True})
            log.info("study %s: trial 0 is the baseline (the default config): %s", name,
                     " ".join(f"{k}={format_value(v)}" for k, v in point.items()))
    return study, parent, invocation


def optimize(cfg) -> optuna.Study:
    """`python -m snnstudy +sweep=NAME`: create or resume the study, run its workers, confirm the
    best, save it as a config and report."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    sweep = OmegaConf.to_container(cfg.sweep, resolve=True)
    epochs = int(cfg.train.epochs)
    check_sweep(sweep, epochs)
    name = study_name(cfg, sweep)
    objs = objectives(sweep)
    space = parse_space(sweep.get("params") or {})
    if not space:
        raise ConfigError("sweep.params", {}, f"sweep {name} searches nothing; name at least one key")
    folds, fold_key = study_folds(cfg, sweep)
    if any(m.startswith("val/") for m, _ in objs) and not (folds or cfg.data.get("val_subjects") or
                                                           cfg.data.get("name") == "multi"):
        raise ConfigError("data.val_subjects", list(cfg.data.get("val_subjects") or []),
                          f"the objective {objs[0][0]} needs a validation split: name training subjects to hold out")
    slurm = launch.check_launcher(sweep, str(cfg.tracking.uri))
    base = _base_overrides(cfg) + (launch.job_overrides(slurm) if slurm else [])
    log.info("study %s: checking the search space (%d parameter(s), each option composed and validated)",
             name, len(space))
    validate_space(space, base)
    tracking_cfg = OmegaConf.to_container(cfg.tracking, resolve=True)
    lock = _lock_path(cfg, name)
    with tracking.file_lock(lock):
        study, parent, invocation = _open_study(name, sweep, space, objs, base, cfg, tracking_cfg, folds)
    out = Path(HydraConfig.get().runtime.output_dir)
    before, _ = counted(study)
    n_workers = int(sweep["n_workers"])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if n_workers > cores and not sweep.get("oversubscribe") and not slurm:
        log.warning("sweep.n_workers=%d on %d core(s): starting %d worker(s) (each trains with a model and its "
                    "data in memory; set sweep.oversubscribe=true to start them all)", n_workers, cores, cores)
        n_workers = sweep["n_workers"] = cores
    log.info("study %s: %d/%d trials so far, storage %s, %d worker(s); MLflow parent run %s",
             name, before, sweep["n_trials"], tracking.redact(sweep["storage"]), n_workers, parent)
    if folds:
        log.info("study %s: %d subject folds %s: a trial trains one model per fold, validated on the fold's "
                 "subjects; the test subjects are in none", name, len(folds), folds)
    threads = None if cfg.train.get("num_threads") else max(1, (os.cpu_count() or 1) // n_workers)
    if slurm:
        threads = slurm.cpus_per_task
    spec = WorkerSpec(
        study_name=name, storage=sweep["storage"], params=flat_params(sweep["params"]),
        base_overrides=base, objectives=objs, n_trials=int(sweep["n_trials"]),
        timeout_s=sweep.get("timeout_s"), sweep=sweep, epochs=epochs, parent_run_id=parent,
        tracking=tracking_cfg, output_dir=str(out), lock_path=str(lock), invocation=invocation, threads=threads,
        folds=folds, fold_key=fold_key,
    )
    c = tracking.client(tracking_cfg["uri"])
    _stop_on_signals()
    hooks = launch.Hooks(job=slurm_job, counted=counted, requeue=_requeue, quiet=_quiet_signals)
    cluster = launch.SlurmLauncher(slurm, out, name, hooks) if slurm else None
    try:
        if cluster is not None:
            if not cluster.run(study, spec, n_workers):
                return study  # sweep.slurm.wait=false: the jobs run on; the same command collects them
        elif n_workers <= 1:
            worker_loop(spec)
        else:
            _run_workers(spec, n_workers)
        check_storage(spec)
        best = None
        if _completed(study):
            # one invocation confirms; another that finishes meanwhile waits here and then reuses its runs
            with tracking.file_lock(lock.with_suffix(".confirm.lock")):
                best = confirmation.confirm(study, spec, int(sweep.get("confirm_seeds") or 0),
                                            int(sweep.get("confirm_top_k") or 1), int(cfg.train.seed),
                                            run_many=cluster.map if cluster else None)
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
    if sweep.get("register_model") and best and best.get("run_ids"):
        version = tracking.register_model(tracking_cfg["uri"], best["run_ids"][0], str(sweep["register_model"]))
        log.info("study %s: the confirmed best (run %s) is model %s version %s", name, best["run_ids"][0],
                 sweep["register_model"], version)
    _stop_if_all_failed(study, c, parent)
    c.set_terminated(parent, "FINISHED")
    report(study, parent, tracking_cfg, objs, best)
    figures = [f"verdict: {best['text']}"] if best else ["verdict: none (no trial completed)"]
    figures.append(f"trials: {len(study.trials)}" + (f", each on {len(folds)} subject folds" if folds else ""))
    if best and best["metrics"]:
        figures += _confirmed_lines(best)
    exp = tracking.experiment_id(c, tracking_cfg["experiment"], tracking_cfg.get("artifact_root"))
    print("\n".join(tracking.summary_lines(f"study {name} done (selected on validation; test reported once)",
                                           figures, out, parent, tracking_cfg["uri"], exp)))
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


def _confirmed_lines(best: dict) -> list[str]:
    m, comp = best["metrics"], best.get("comparison")
    lines = [f"confirmed over seeds {best['seeds']} x {best['folds']} fold(s): trial {best['trial']} val accuracy "
             f"{confirm_text(m, 'val')}, test {confirm_text(m, 'test')}; baseline val "
             f"{confirm_text(m, 'val', baseline=True)}, test {confirm_text(m, 'test', baseline=True)}"]
    if comp is not None:
        lines.append(f"method: {comp.method()}; the smallest difference this design detects (80% power): "
                     f"{100 * comp.detectable:.1f} points")
    if best.get("test_comparison") is not None:
        lines.append(f"test, for the record (never used for a choice): {best['test_comparison'].points()}")
    return lines


def _completed(study) -> bool:
    return any(t.state == TrialState.COMPLETE for t in study.get_trials(deepcopy=False))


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


def _end_abandoned(c, spec: WorkerSpec, stopped: set[str], why: str) -> None:
    """The runs no trial points to yet (or whose own clean-up was cut short) are ended too."""
    try:
        for run_id in tracking.end_abandoned_runs(c, spec.parent_run_id, stopped, why):
            log.info("MLflow run %s was left running by a stopped process: ended as KILLED", run_id)
    except Exception as exc:  # the store is unreachable: say so, the trials themselves are safe
        log.warning("could not close the abandoned MLflow runs: %s", tracking.redact(exc))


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


# --------------------------------------------------------------------------------------------
# The best trials of the search
# --------------------------------------------------------------------------------------------


def _best_trials(study: optuna.Study) -> list:
    """The best trial (each Pareto-front trial for several objectives), resolved to the trial
    that trained when the best reused an earlier result."""
    trials = study.get_trials(deepcopy=False)
    best = study.best_trials if len(study.directions) > 1 else [study.best_trial]
    by_number = {t.number: t for t in trials}
    out = [by_number.get(t.user_attrs.get(DUPLICATE_ATTR), t) for t in best]
    return list({t.number: t for t in out}.values())


# --------------------------------------------------------------------------------------------
# The printed summary
# --------------------------------------------------------------------------------------------


def report(study: optuna.Study, parent: str, tracking_cfg: Mapping, objs, best: dict | None = None) -> None:
    """Print the confirmed best and all trials; log figures and a CSV to the parent run."""
    import tempfile

    trials = study.get_trials(deepcopy=False)
    metrics = ", ".join(m for m, _ in objs)
    print(f"\nstudy {study.study_name}: {len(trials)} trials ({metrics}; selected on validation, test reported once)")
    print(f"{'trial':>5} {'values':<18} {'state':<24} params")
    for t in trials:
        vals = "" if t.values is None else " ".join(f"{v:.4f}" for v in t.values)
        params = " ".join(f"{k}={format_value(v)}" for k, v in t.params.items())
        print(f"{t.number:>5} {vals:<18} {trial_label(t):<24} {params}")
    if not _completed(study):
        print("no trial completed")
        return
    if best:
        print(f"verdict: {best['text']}")
        for line in _confirmed_lines(best) if best["metrics"] else []:
            print(f"  {line}")
    for t in _best_trials(study):
        print(f"best: trial {t.number} values {t.values} params {t.params}")
    c = tracking.client(tracking_cfg["uri"])
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / TRIALS_CSV
        study.trials_dataframe().to_csv(csv, index=False)
        c.log_artifact(parent, str(csv))
    if len(objs) == 1 and math.isfinite(study.best_value):
        c.log_metric(parent, f"{BEST_PREFIX}{objs[0][0]}", float(study.best_value))
    _log_figures(study, parent, c, objs)


def _log_figures(study, parent, c, objs) -> None:
    import matplotlib.pyplot as plt

    from snnstudy.plots import optuna_figures

    for fname, fig in optuna_figures(study, [m for m, _ in objs]).items():
        c.log_figure(parent, fig, fname)
        plt.close(fig)

