"""Where a study's workers run: processes on this machine (``sweep.launcher=local``) or SLURM
jobs (``sweep.launcher=slurm``).

Under SLURM the main process submits ``sweep.n_workers`` jobs as one job array through submitit;
each job runs the same ask/tell worker loop against the study's storage, so a batch never waits
for its slowest trial (the reason not to use Hydra's submitit launcher). The study, its parent
run and its baseline exist before anything is submitted. A job that SLURM signals (scancel, its
time limit, preemption) fails its running trial as interrupted and queues it again; a job that
dies without a word leaves its trial to the heartbeat. Confirmation runs are jobs too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import subprocess
import time
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from urllib.parse import urlparse

from snnstudy.errors import ConfigError, StopError
from snnstudy.records import INTERRUPTED_ATTR, SLURM_JOB_ATTR, SLURM_JOBS_ATTR, SLURM_SUBMITTED_ATTR

log = logging.getLogger(__name__)

LAUNCHERS = ("local", "slurm")


@dataclasses.dataclass
class SlurmSettings:
    """``sweep.slurm.*``: what each job asks SLURM for (docs/cluster.md)."""

    partition: str | None = None
    time_min: int = 60
    signal_delay_s: int = 90
    cpus_per_task: int = 1
    mem_gb: float = 4.0
    gpus_per_task: int = 0
    account: str | None = None
    qos: str | None = None
    array_parallelism: int | None = None
    setup: list = dataclasses.field(default_factory=list)
    additional: dict = dataclasses.field(default_factory=dict)
    wait: bool = True
    poll_s: float = 10.0


_AT_LEAST = {"time_min": 1, "signal_delay_s": 0, "cpus_per_task": 1, "mem_gb": 0.1, "gpus_per_task": 0,
             "array_parallelism": 1, "poll_s": 0.1}


def slurm_settings(sweep: Mapping) -> SlurmSettings:
    """``sweep.slurm`` typed and range-checked, naming the first key that is wrong."""
    given = dict(sweep.get("slurm") or {})
    hints = typing.get_type_hints(SlurmSettings)
    out = {}
    for f in dataclasses.fields(SlurmSettings):
        if f.name not in given:
            continue
        v, key, hint = given.pop(f.name), f"sweep.slurm.{f.name}", hints[f.name]
        optional = type(None) in typing.get_args(hint)
        base = next((a for a in typing.get_args(hint) if a is not type(None)), hint)
        if v is None and optional:
            out[f.name] = None
            continue
        if base is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(v, bool) != (base is bool) or not isinstance(v, base):
            raise ConfigError(key, v, f"a {base.__name__}" + (" or null" if optional else ""))
        if f.name in _AT_LEAST and v < _AT_LEAST[f.name]:
            raise ConfigError(key, v, f"at least {_AT_LEAST[f.name]}")
        if f.name == "setup" and not all(isinstance(line, str) for line in v):
            raise ConfigError(key, v, "a list of shell lines (strings)")
        if f.name == "additional" and not all(isinstance(k, str) and not isinstance(x, dict | list)
                                              for k, x in v.items()):
            raise ConfigError(key, v, "sbatch options as {name: value}, e.g. {constraint: a100}")
        out[f.name] = v
    if given:
        raise ConfigError(f"sweep.slurm.{next(iter(given))}", given[next(iter(given))],
                          f"unknown SLURM setting; known: {[f.name for f in dataclasses.fields(SlurmSettings)]}")
    s = SlurmSettings(**out)
    if s.signal_delay_s >= 60 * s.time_min:
        raise ConfigError("sweep.slurm.signal_delay_s", s.signal_delay_s,
                          f"less than the job's time limit ({s.time_min} min = {60 * s.time_min} s)")
    return s


def check_launcher(sweep: Mapping, tracking_uri: str) -> SlurmSettings | None:
    """Refuse, before any study or job exists, what cannot work where the workers will run."""
    from snnstudy.tracking import redact

    launcher = sweep.get("launcher", "local")
    if launcher not in LAUNCHERS:
        raise ConfigError("sweep.launcher", launcher, f"choose one of {list(LAUNCHERS)}")
    if launcher == "local":
        return None
    settings = slurm_settings(sweep)
    storage = str(sweep["storage"])
    if storage.startswith("sqlite"):
        raise ConfigError("sweep.storage", redact(storage), "SQLite locks or corrupts when SLURM jobs share it "
                          "(over a network file system above all): use PostgreSQL "
                          "(sweep.storage=postgresql+psycopg2://USER:PASSWORD@HOST/DB), or, for jobs on one node, "
                          "Optuna's journal file on a local disk (sweep.storage=journal:///tmp/NAME.log)")
    scheme = urlparse(str(tracking_uri)).scheme
    if scheme in ("", "file", "sqlite") or len(scheme) == 1:  # a path (C: on Windows), ./mlruns or a db file
        raise ConfigError("tracking.uri", redact(str(tracking_uri)), "a local MLflow store is not shared by "
                          "SLURM jobs: start an MLflow server (mlflow server --backend-store-uri "
                          "postgresql://... --host 0.0.0.0 --port 5000) and set tracking.uri=http://HOST:5000")
    if shutil.which("sbatch") is None:
        raise ConfigError("sweep.launcher", "slurm", "no sbatch on PATH: run the study on a SLURM login node")
    try:
        import submitit  # noqa: F401
    except ImportError:
        raise ConfigError("sweep.launcher", "slurm", "needs submitit: pip install 'snnstudy[slurm]' "
                          "(or pip install submitit)") from None
    return settings


def job_overrides(settings: SlurmSettings) -> list[str]:
    """What a job's runs need beyond the study's own overrides."""
    return ["train.device=cuda"] if settings.gpus_per_task >= 1 else []


# --------------------------------------------------------------------------------------------
# Inside a job
# --------------------------------------------------------------------------------------------


def this_job() -> str:
    """The SLURM id of the running task: ``ARRAY_TASK`` for an array task, else the job id."""
    array, task = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    return f"{array}_{task}" if array and task else os.environ.get("SLURM_JOB_ID", "")


# --------------------------------------------------------------------------------------------
# The main process
# --------------------------------------------------------------------------------------------


def _executor(folder: Path, settings: SlurmSettings, name: str):
    import submitit

    logging.getLogger("submitit").setLevel(logging.ERROR)  # "Bypassing sacct error" on clusters without accounting
    ex = submitit.SlurmExecutor(folder=str(folder / "%j"))
    params = dict(job_name=name, time=settings.time_min, cpus_per_task=settings.cpus_per_task,
                  mem=f"{max(1, round(settings.mem_gb * 1024))}M", signal_delay_s=settings.signal_delay_s,
                  setup=list(settings.setup), additional_parameters=dict(settings.additional),
                  array_parallelism=settings.array_parallelism or 256)
    for key in ("partition", "account", "qos"):
        if getattr(settings, key):
            params[key] = getattr(settings, key)
    if settings.gpus_per_task:
        params["gpus_per_task"] = settings.gpus_per_task
    ex.update_parameters(**params)
    return ex


def queued(job_ids: Sequence[str]) -> set[str]:
    """The tasks of these jobs that SLURM still holds (pending or running), one id per task."""
    arrays = {str(j).split("_")[0] for j in job_ids}
    if not arrays:
        return set()
    try:  # the whole queue, filtered here: squeue -j fails on ids the controller has forgotten
        out = subprocess.run(["squeue", "-h", "-r", "-o", "%i"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise StopError(f"squeue: cannot read the SLURM queue ({exc})") from None
    if out.returncode != 0:
        raise StopError(f"squeue: cannot read the SLURM queue: {out.stderr.strip()[:300]}")
    return {j for j in (line.strip() for line in out.stdout.splitlines()) if j.split("_")[0] in arrays}


def cancel(job_ids: Sequence[str]) -> None:
    arrays = sorted({str(j).split("_")[0] for j in job_ids})
    if arrays:
        with contextlib.suppress(OSError, subprocess.TimeoutExpired):
            subprocess.run(["scancel", *arrays], capture_output=True, timeout=60)


def _requeue_lost(study, jobs: set[str], requeue: Callable) -> int:
    """Trials still RUNNING although the job that ran them is gone: failed and queued again."""
    import optuna
    from optuna.trial import TrialState

    n = 0
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if t.user_attrs.get(SLURM_JOB_ATTR) in jobs:
            with contextlib.suppress(Exception):
                requeue(study, optuna.Trial(study, t._trial_id))
                n += 1
    return n


@dataclasses.dataclass
class Hooks:
    """What the launcher needs of the study loop (given by ``snnstudy.study``, which imports this
    module, not the other way round): the job's body, the trial count, the re-queue of an
    interrupted trial, and the switch that makes a clean-up deaf to further stop requests."""

    job: Callable  # job(spec): a module-level function, pickled by reference into each job
    counted: Callable  # counted(study) -> (trials that count, trials running)
    requeue: Callable  # requeue(study, trial)
    quiet: Callable  # quiet()


class SlurmLauncher:
    """Submits, watches and, on Ctrl-C, cancels the study's jobs."""

    def __init__(self, settings: SlurmSettings, out_dir: str | Path, name: str, hooks: Hooks):
        self.settings, self.folder, self.name, self.hooks = settings, Path(out_dir) / "slurm", name, hooks

    def _submit(self, study, spec, n: int) -> list:
        from dataclasses import replace

        ex = _executor(self.folder, self.settings, f"snnstudy-{self.name}")
        specs = [replace(spec, worker=i, extra={}) for i in range(n)]
        t0 = time.time()
        jobs = ex.map_array(self.hooks.job, specs)
        study.set_user_attr(SLURM_JOBS_ATTR, [*study.user_attrs.get(SLURM_JOBS_ATTR, []), *[j.job_id for j in jobs]])
        if SLURM_SUBMITTED_ATTR not in study.user_attrs:
            study.set_user_attr(SLURM_SUBMITTED_ATTR, t0)
        array = jobs[0].job_id.split("_")[0]
        print(f"study {self.name}: submitted {n} SLURM job(s) as array {array} ({', '.join(j.job_id for j in jobs)})\n"
              f"  logs:  {self.folder}/{array}_*/\n"
              f"  watch: squeue -j {array}    cancel: scancel {array}\n"
              f"  trials: optuna-dashboard {self._storage_hint(spec.storage)}", flush=True)
        return [j.job_id for j in jobs]

    @staticmethod
    def _storage_hint(url: str) -> str:
        from snnstudy.tracking import redact

        return redact(url)

    def run(self, study, spec, n_workers: int) -> bool:
        """Submit (or find the jobs of an earlier invocation), then wait unless ``wait=false``.
        True when the workers are done and the study can be confirmed."""
        earlier = list(study.user_attrs.get(SLURM_JOBS_ATTR, []))
        alive = queued(earlier)
        n, _ = self.hooks.counted(study)
        if alive:
            print(f"study {self.name}: {len(alive)} SLURM job(s) of an earlier invocation still queued or "
                  f"running ({', '.join(sorted(alive))}): collecting them", flush=True)
            jobs = sorted(alive)
        elif n < spec.n_trials:
            jobs = self._submit(study, spec, n_workers)
        else:
            return True
        if not self.settings.wait:
            print(f"study {self.name}: not waiting (sweep.slurm.wait=false); run the same command again to "
                  f"collect the trials and confirm the best", flush=True)
            return False
        self.wait(study, spec, jobs, n_workers)
        return True

    def wait(self, study, spec, jobs: list[str], n_workers: int) -> None:
        from snnstudy import progress

        restarts = 0
        bar = progress.bar(total=spec.n_trials, desc=f"study {self.name} (SLURM)", unit="trial")
        shown = 0
        try:
            while True:
                alive = queued(jobs)
                finished = sum(1 for t in study.get_trials(deepcopy=False) if t.state.is_finished()
                               and not t.user_attrs.get(INTERRUPTED_ATTR))
                if finished > shown:
                    bar.update(finished - shown)
                    shown = finished
                gone = set(jobs) - alive
                if gone:
                    _requeue_lost(study, gone, self.hooks.requeue)
                if not alive:
                    n, running = self.hooks.counted(study)
                    if n < spec.n_trials and not running and restarts < 2 and not self._timed_out(study, spec):
                        restarts += 1
                        log.warning("study %s: every job ended with %d/%d trials; submitting %d again",
                                    self.name, n, spec.n_trials, n_workers)
                        jobs = self._submit(study, spec, n_workers)
                        continue
                    break
                time.sleep(self.settings.poll_s)
        except KeyboardInterrupt:
            self.hooks.quiet()
            log.info("cancelling %d SLURM job(s): scancel %s", len(jobs),
                     " ".join(sorted({j.split('_')[0] for j in jobs})))
            cancel(jobs)
            deadline = time.monotonic() + 60  # the jobs re-queue their own trials on SIGTERM
            while queued(jobs) and time.monotonic() < deadline:
                time.sleep(1)
            _requeue_lost(study, set(jobs), self.hooks.requeue)
            raise
        finally:
            bar.close()

    @staticmethod
    def _timed_out(study, spec) -> bool:
        started = study.user_attrs.get(SLURM_SUBMITTED_ATTR)
        return spec.timeout_s is not None and started is not None and time.time() - started > spec.timeout_s

    def map(self, fn: Callable, args: Sequence, name: str) -> list:
        """``fn`` over ``args`` as one job array (the confirmation runs); Ctrl-C cancels it."""
        ex = _executor(self.folder, self.settings, f"snnstudy-{self.name}-{name}")
        jobs = ex.map_array(fn, list(args))
        ids = [j.job_id for j in jobs]
        print(f"study {self.name}: {len(jobs)} {name} run(s) submitted as SLURM array {ids[0].split('_')[0]}",
              flush=True)
        try:
            while queued(ids):
                time.sleep(self.settings.poll_s)
            out = []
            for j in jobs:
                try:
                    out.append(j.result())
                except Exception as exc:
                    raise StopError(f"SLURM job {j.job_id} ({name}) failed: {str(exc).strip().splitlines()[-1][:300]}"
                                    f" (log: {j.paths.stdout})") from None
            return out
        except KeyboardInterrupt:
            cancel(ids)
            raise
