"""Studies: Optuna searches over Hydra-composed configs, recorded as MLflow parent + child runs.

Why our own loop (and not hydra-optuna-sweeper): it pins optuna < 3, waits for the slowest trial
of each batch, cannot prune and loses its counts on resume. Here each worker asks for one trial
at a time, composes its config with Hydra's compose API, trains it (reporting every epoch to the
pruner) and tells the result. The study lives in an Optuna RDB storage (sqlite by default,
PostgreSQL to scale out), so running the same command again resumes it, and several workers or
machines cooperate on it. Heartbeats let a killed worker's trial be failed and re-run with the
same parameters.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import math
import multiprocessing as mp
import os
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import optuna
from optuna.trial import TrialState

from snnstudy import tracking
from snnstudy.compose import command_overrides, compose, fingerprint
from snnstudy.records import (
    ARM_TAG,
    DUPLICATE_ATTR,
    ERROR_ATTR,
    ERROR_TAG,
    FINGERPRINT_ATTR,
    KIND_TAG,
    PARENT_RUN_ATTR,
    RUN_ID_ATTR,
    STATE_TAG,
    STUDY_TAG,
    TRIAL_TAG,
    TRIALS_CSV,
    WORKER_ATTR,
    duplicate_note,
)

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


class Pruned(optuna.TrialPruned, tracking.StoppedEarly):
    """Raised inside a trial's training loop when the pruner stops it."""


# --------------------------------------------------------------------------------------------
# The search space: Hydra's sweep grammar -> Optuna distributions
# --------------------------------------------------------------------------------------------


def format_value(v) -> str:
    """A Python value back in Hydra's override syntax."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, list | tuple):
        return "[" + ",".join(format_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{format_value(x)}" for k, x in v.items()) + "}"
    return str(v)


@dataclass(frozen=True)
class Param:
    """One searched key: categorical over override strings, or an int/float range."""

    key: str
    kind: str  # categorical | int | float
    choices: tuple = ()  # Optuna-storable values: str/int/float/bool, or a list's override string
    low: float = 0
    high: float = 0
    step: float | None = None
    log: bool = False

    def suggest(self, trial: optuna.Trial) -> str:
        if self.kind == "categorical":
            return format_value(trial.suggest_categorical(self.key, list(self.choices)))
        if self.kind == "int":
            return str(trial.suggest_int(self.key, int(self.low), int(self.high), step=int(self.step or 1),
                                         log=self.log))
        return format_value(trial.suggest_float(self.key, self.low, self.high, step=self.step, log=self.log))

    def grid(self) -> list:
        if self.kind == "categorical":
            return list(self.choices)
        if self.kind == "int":
            return list(range(int(self.low), int(self.high) + 1, int(self.step or 1)))
        if self.step is None:
            raise ValueError(f"sweep.params.{self.key}: the grid sampler needs choice() or range(), "
                             f"not a continuous interval")
        n = int(round((self.high - self.low) / self.step))
        return [self.low + i * self.step for i in range(n + 1)]


def parse_space(params: Mapping[str, str]) -> dict[str, Param]:
    """``sweep.params`` written in Hydra's sweep grammar, as Optuna-ready parameters."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep

    parser = OverridesParser.create()
    space: dict[str, Param] = {}
    for key, expr in _flat(params or {}).items():
        try:
            (ov,) = parser.parse_overrides([f"{key}={expr}"])
        except Exception as exc:
            raise ValueError(f"sweep.params.{key}: cannot parse {expr!r}: {exc}") from exc
        v = ov.value()
        log_scale = "log" in getattr(v, "tags", set())
        if isinstance(v, ChoiceSweep):
            native = (str, int, float, bool)
            space[key] = Param(key, "categorical",
                               tuple(x if isinstance(x, native) else format_value(x) for x in v.list))
        elif isinstance(v, RangeSweep):
            # Hydra's range excludes stop (Python's semantics); Optuna's high is inclusive.
            start, stop, step = v.start, v.stop, v.step
            if step == 0 or (stop - start) / step <= 0:
                raise ValueError(f"sweep.params.{key}: {expr} is empty")
            n = math.ceil((stop - start) / step - 1e-9)
            last = start + (n - 1) * step
            lo, hi = min(start, last), max(start, last)
            if all(isinstance(x, int) for x in (start, stop, step)):
                space[key] = Param(key, "int", low=lo, high=hi, step=abs(step), log=log_scale)
            else:
                space[key] = Param(key, "float", low=float(lo), high=float(hi), step=abs(float(step)))
        elif isinstance(v, IntervalSweep):
            kind = "int" if isinstance(v.start, int) and isinstance(v.end, int) else "float"
            space[key] = Param(key, kind, low=v.start, high=v.end, log=log_scale)
        else:
            raise ValueError(f"sweep.params.{key}: {expr!r} is not a sweep (use choice, range or interval)")
    return space


def _flat(params: Mapping, prefix: str = "") -> dict[str, str]:
    """YAML writes ``encoding.polarity: ...``; the command line nests it: accept both."""
    out = {}
    for k, v in params.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = str(v)
    return out


def validate_space(space: Mapping[str, Param], base_overrides: Sequence[str]) -> None:
    """Compose once per categorical option (and once for each range end) so an unknown key or
    option fails before any trial starts, naming it."""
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


def _exists(cfg, key: str) -> bool:
    from omegaconf import OmegaConf

    return OmegaConf.select(cfg, key, default="__missing__", throw_on_missing=False) != "__missing__"


# --------------------------------------------------------------------------------------------
# Optuna plumbing
# --------------------------------------------------------------------------------------------


def make_storage(url: str, heartbeat_s: int = HEARTBEAT_S, grace_s: int = GRACE_S) -> optuna.storages.RDBStorage:
    return optuna.storages.RDBStorage(
        url,
        heartbeat_interval=int(heartbeat_s),
        grace_period=int(grace_s),
        heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=2),
    )


def make_sampler(sweep: Mapping, space: Mapping[str, Param], worker: int):
    name, seed = sweep["sampler"], sweep.get("seed")
    seed = None if seed is None else int(seed) + worker  # workers must not draw the same points
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "grid":
        return optuna.samplers.GridSampler({k: p.grid() for k, p in space.items()}, seed=seed)
    if name == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    if name == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    raise ValueError(f"sweep.sampler={name!r}: choose tpe, random, grid, cmaes or nsga2")


def make_pruner(sweep: Mapping, epochs: int, n_objectives: int):
    name = sweep["pruner"]
    if name not in ("median", "hyperband", "none"):
        raise ValueError(f"sweep.pruner={name!r}: choose median, hyperband or none")
    if name == "none" or n_objectives > 1:  # Optuna cannot prune multi-objective studies
        return optuna.pruners.NopPruner()
    warmup = int(sweep.get("pruner_warmup_epochs", 1))
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=int(sweep.get("pruner_startup_trials", 3)),
                                           n_warmup_steps=warmup)
    return optuna.pruners.HyperbandPruner(min_resource=max(warmup, 1), max_resource=max(epochs, 1))


def objectives(sweep: Mapping) -> list[tuple[str, str]]:
    out = []
    for o in sweep["objectives"]:
        d = o.get("direction", "maximize")
        if d not in ("maximize", "minimize"):
            raise ValueError(f"sweep.objectives: direction {d!r} must be maximize or minimize")
        out.append((o["metric"], d))
    if not out:
        raise ValueError("sweep.objectives: name at least one metric")
    return out


def counted(study: optuna.Study) -> tuple[int, int]:
    """(trials that count towards n_trials, trials still running).

    A trial counts once it completed, was pruned, failed with an error of its own, or is running.
    A trial failed because its worker died (no error attribute) does not count: its retry does.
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


@contextlib.contextmanager
def _lock(path: Path):
    """Serialise 'count, then ask' among this machine's workers, so n_trials is exact."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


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
                c.set_tag(run_id, STATE_TAG, "failed")
                c.set_tag(run_id, ERROR_TAG, "worker died (no heartbeat); the trial is re-run")
                c.set_terminated(run_id, "KILLED")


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

    def on_epoch(epoch, metrics):
        if prune and primary in metrics:
            trial.report(float(metrics[primary]), epoch)
            if trial.should_prune():
                raise Pruned(f"pruned at epoch {epoch} ({primary}={metrics[primary]:.4f})")

    def on_start(run_id):
        trial.set_user_attr(RUN_ID_ATTR, run_id)

    out = Path(spec.output_dir) / f"trial-{trial.number:04d}"
    tags = {STUDY_TAG: spec.study_name, TRIAL_TAG: str(trial.number), KIND_TAG: "trial"}
    result = run(cfg, output_dir=out, progress=False, on_epoch=on_epoch, parent_run_id=spec.parent_run_id,
                 extra_tags=tags, on_start=on_start, run_name=f"{spec.study_name}-{trial.number}")
    values = []
    for metric, _ in spec.objectives:
        value = result.get(metric, result["history"][-1].get(metric) if result["history"] else None)
        if value is None:
            raise KeyError(f"sweep.objectives: the run has no metric {metric!r}")
        values.append(float(value))
    return values


def _finished_twin(study: optuna.Study, number: int, fp: str):
    """An earlier finished trial (complete first, else pruned) of the same config, or None."""
    twins = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED))
             if t.number != number and t.user_attrs.get(FINGERPRINT_ATTR) == fp]
    twins.sort(key=lambda t: (t.state != TrialState.COMPLETE, t.number))
    return twins[0] if twins else None


def worker_loop(spec: WorkerSpec) -> int:
    """Ask, run and tell trials until the study has n_trials (or the timeout passes)."""
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][worker %(process)d] %(message)s")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    space = parse_space(spec.params)
    storage = make_storage(spec.storage, *_beats(spec.sweep))
    study = optuna.load_study(study_name=spec.study_name, storage=storage,
                              sampler=make_sampler(spec.sweep, space, spec.worker),
                              pruner=make_pruner(spec.sweep, spec.epochs, len(spec.objectives)))
    start, done = time.monotonic(), 0
    while True:
        with _lock(Path(spec.lock_path)):
            optuna.storages.fail_stale_trials(study)
            n, running = counted(study)
            timed_out = spec.timeout_s is not None and time.monotonic() - start > spec.timeout_s
            trial = study.ask() if n < spec.n_trials and not timed_out else None
        _close_orphans(study, spec.tracking)
        if trial is None:
            if running and not timed_out:  # maybe a dead worker's trial: wait for its retry
                time.sleep(5)
                continue
            return done
        state, values = TrialState.COMPLETE, None
        trial.set_user_attr(WORKER_ATTR, f"{os.uname().nodename}:{os.getpid()}")
        with _Heartbeat(storage, trial._trial_id, _beats(spec.sweep)[0]):
            try:
                values = _run_trial(spec, space, study, trial)
            except optuna.TrialPruned:
                state = TrialState.PRUNED
            except Exception as exc:  # the study goes on; the error is kept with the trial
                state = TrialState.FAIL
                trial.set_user_attr(ERROR_ATTR, f"{type(exc).__name__}: {exc}"[:4000])
                log.warning("trial %d failed: %s: %s", trial.number, type(exc).__name__, exc)
        study.tell(trial, values, state=state)
        log.info("trial %d %s %s", trial.number, state.name.lower(), values or "")
        done += 1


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


def _parent_run(study: optuna.Study, cfg, tracking_cfg) -> str:
    from omegaconf import OmegaConf

    c = tracking.client(tracking_cfg["uri"])
    run_id = study.user_attrs.get(PARENT_RUN_ATTR)
    if run_id:
        with contextlib.suppress(Exception):
            c.update_run(run_id, status="RUNNING")
            return run_id
    exp = tracking.experiment_id(c, tracking_cfg["experiment"], tracking_cfg.get("artifact_root"))
    tags = {STUDY_TAG: study.study_name, ARM_TAG: str(cfg.arm.name), KIND_TAG: "study",
            **tracking.provenance()}
    run = c.create_run(exp, run_name=study.study_name, tags=tags)
    sweep = OmegaConf.to_container(cfg.sweep, resolve=True)
    tracking.log_params(c, run.info.run_id, tracking.flatten({"sweep": sweep}))
    study.set_user_attr(PARENT_RUN_ATTR, run.info.run_id)
    return run.info.run_id


def optimize(cfg) -> optuna.Study:
    """`python -m snnstudy +sweep=NAME`: create or resume the study, run its workers, report."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    sweep = OmegaConf.to_container(cfg.sweep, resolve=True)
    name = sweep.get("study_name") or sweep["name"]
    objs = objectives(sweep)
    space = parse_space(sweep.get("params") or {})
    if not space:
        raise ValueError(f"sweep {name}: sweep.params is empty; nothing to search")
    base = _base_overrides(cfg)
    validate_space(space, base)
    make_sampler(sweep, space, 0), make_pruner(sweep, int(cfg.train.epochs), len(objs))  # fail fast

    # Storage, study and MLflow DB are created here, once, before any worker starts.
    storage = make_storage(sweep["storage"], *_beats(sweep))
    study = optuna.create_study(study_name=name, storage=storage, load_if_exists=True,
                                directions=[d for _, d in objs])
    if list(study.directions) != [optuna.study.StudyDirection[d.upper()] for _, d in objs]:
        raise ValueError(f"study {name!r} exists with other directions; pick another sweep.study_name")
    tracking_cfg = OmegaConf.to_container(cfg.tracking, resolve=True)
    parent = _parent_run(study, cfg, tracking_cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    before, _ = counted(study)
    log.info("study %s: %d/%d trials so far, storage %s, %d worker(s); MLflow parent run %s",
             name, before, sweep["n_trials"], tracking.redact(sweep["storage"]), sweep["n_workers"], parent)
    spec = WorkerSpec(
        study_name=name, storage=sweep["storage"], params=_flat(sweep["params"]),
        base_overrides=base, objectives=objs, n_trials=int(sweep["n_trials"]),
        timeout_s=sweep.get("timeout_s"), sweep=sweep, epochs=int(cfg.train.epochs), parent_run_id=parent,
        tracking=tracking_cfg, output_dir=str(out), lock_path=str(Path(cfg.cache_dir).expanduser()
                                                                  / "locks" / f"{name}.lock"),
    )
    n_workers = int(sweep["n_workers"])
    try:
        if n_workers <= 1:
            worker_loop(spec)
        else:
            _run_workers(spec, n_workers)
    finally:
        c = tracking.client(tracking_cfg["uri"])
        c.set_terminated(parent, "FINISHED")
    report(study, parent, tracking_cfg, objs)
    return study


def _run_workers(spec: WorkerSpec, n_workers: int) -> None:
    """K spawned workers; one that dies is replaced (its trial is retried via heartbeats)."""
    ctx = mp.get_context("spawn")

    def start(i):
        s = WorkerSpec(**{**spec.__dict__, "worker": i})
        p = ctx.Process(target=worker_loop, args=(s,), name=f"snnstudy-worker-{i}")
        p.start()
        return p

    procs = {i: start(i) for i in range(n_workers)}
    restarts = 0
    while procs:
        time.sleep(1)
        for i, p in list(procs.items()):
            if p.is_alive():
                continue
            p.join()
            del procs[i]
            if p.exitcode != 0 and restarts < 2 * n_workers:
                log.warning("worker %d died (exit code %s); starting a replacement", i, p.exitcode)
                restarts += 1
                procs[i] = start(n_workers + restarts)


def report(study: optuna.Study, parent: str, tracking_cfg: Mapping, objs) -> None:
    """Print the best trial(s) and all trials; log figures and a CSV to the parent run."""
    import tempfile

    trials = study.get_trials(deepcopy=False)
    rows = []
    for t in trials:
        vals = "" if t.values is None else " ".join(f"{v:.4f}" for v in t.values)
        params = " ".join(f"{k}={v}" for k, v in t.params.items())
        params += duplicate_note(t)
        rows.append(f"{t.number:>5} {t.state.name:<8} {vals:<18} {params}")
    metrics = ", ".join(m for m, _ in objs)
    print(f"\nstudy {study.study_name}: {len(trials)} trials ({metrics})")
    print(f"{'trial':>5} {'state':<8} {'values':<18} params")
    print("\n".join(rows))
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    if not complete:
        print("no trial completed")
        return
    best = study.best_trials if len(objs) > 1 else [study.best_trial]
    for t in best:
        print(f"best: trial {t.number} values {t.values} params {t.params}")
    c = tracking.client(tracking_cfg["uri"])
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / TRIALS_CSV
        study.trials_dataframe().to_csv(csv, index=False)
        c.log_artifact(parent, str(csv))
    if len(objs) == 1:
        c.log_metric(parent, f"best/{objs[0][0]}", float(study.best_value))
    _log_figures(study, parent, c, objs)


def _log_figures(study, parent, c, objs) -> None:
    import matplotlib.pyplot as plt

    from snnstudy.plots import optuna_figures

    for fname, fig in optuna_figures(study, [m for m, _ in objs]).items():
        c.log_figure(parent, fig, fname)
        plt.close(fig)
