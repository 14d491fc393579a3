"""Studies under SLURM (sweep.launcher=slurm): settings and stores checked before any job, and, on
a real one-node cluster (.ci/slurm.sh) with PostgreSQL, job arrays that finish a study, survive
scancel and time limits with no trial lost, and can be collected by a later invocation."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from conftest import TINY_DATA, free_port, wait_for_health
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from snnstudy import launch
from snnstudy.errors import ConfigError
from snnstudy.records import INTERRUPTED_ATTR, RETRY_OF_ATTR, SLURM_JOB_ATTR, SLURM_SUBMITTED_ATTR

PG = os.environ.get("SNNSTUDY_TEST_POSTGRES")
CLUSTER = bool(os.environ.get("SNNSTUDY_TEST_SLURM")) and shutil.which("sbatch") is not None
needs_cluster = pytest.mark.skipif(not (CLUSTER and PG), reason="needs a SLURM cluster (SNNSTUDY_TEST_SLURM, set "
                                   "by .ci/slurm.sh) and PostgreSQL (SNNSTUDY_TEST_POSTGRES, set by .ci/postgres.sh)")
# one pytest worker runs them all (--dist loadgroup): they share the cluster, its queue and 2 CPUs
pytestmark = pytest.mark.xdist_group("slurm")
SPACE = "{encoding.dt_ms: 'choice(10, 20)', encoding.sample_ms: 'choice(200, 300)'}"


# --------------------------------------------------------------------------------------------
# Before anything is submitted
# --------------------------------------------------------------------------------------------


def test_slurm_settings_are_typed_and_named():
    s = launch.slurm_settings({"slurm": {"time_min": 30, "cpus_per_task": 2, "mem_gb": 3, "setup": ["module load x"],
                                         "additional": {"constraint": "a100"}, "partition": None}})
    assert (s.time_min, s.cpus_per_task, s.mem_gb, s.setup) == (30, 2, 3.0, ["module load x"])
    for bad, key in [({"time_min": "1h"}, "sweep.slurm.time_min"), ({"cpus_per_task": 0}, "sweep.slurm.cpus_per_task"),
                     ({"wait": "no"}, "sweep.slurm.wait"), ({"setup": "module load x"}, "sweep.slurm.setup"),
                     ({"additional": {"x": [1]}}, "sweep.slurm.additional"), ({"gpus": 1}, "sweep.slurm.gpus"),
                     ({"time_min": 1, "signal_delay_s": 90}, "sweep.slurm.signal_delay_s")]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            launch.slurm_settings({"slurm": bad})
    assert launch.job_overrides(launch.SlurmSettings(gpus_per_task=1)) == ["train.device=cuda"]


def test_cluster_refuses_stores_that_jobs_cannot_share():
    pg = "postgresql+psycopg2://u:secret@db/x"
    with pytest.raises(ConfigError, match="SQLite.*PostgreSQL.*journal") as e:
        launch.check_launcher({"launcher": "slurm", "storage": "sqlite:////tmp/o.db"}, "http://mlflow:5000")
    with pytest.raises(ConfigError, match="tracking.uri.*MLflow server"):
        launch.check_launcher({"launcher": "slurm", "storage": pg}, "sqlite:////tmp/mlflow.db")
    with pytest.raises(ConfigError, match="tracking.uri"):
        launch.check_launcher({"launcher": "slurm", "storage": pg}, "./mlruns")
    with pytest.raises(ConfigError, match="sweep.launcher"):
        launch.check_launcher({"launcher": "pbs", "storage": pg}, "http://mlflow:5000")
    assert launch.check_launcher({"launcher": "local", "storage": "sqlite:///x.db"}, "sqlite:///m.db") is None
    assert "secret" not in str(e.value)


def test_journal_storage_runs_trials(tmp_path):
    from snnstudy.study import make_storage

    storage = make_storage(f"journal://{tmp_path}/study.log")
    study = optuna.create_study(study_name="j", storage=storage)
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=3)
    assert len(optuna.load_study(study_name="j", storage=make_storage(f"journal://{tmp_path}/study.log")).trials) == 3
    with pytest.raises(ConfigError, match="journal:///ABSOLUTE"):
        make_storage("journal://relative.log")


def _cmd(root, *extra, tracking="sqlite", storage=None, name="sl"):
    return [sys.executable, "-m", "snnstudy", "+sweep=event_encoding", *TINY_DATA,
            f"tracking.uri={tracking}", f"cache_dir={root}/cache", "~sweep.params", f"+sweep.params={SPACE}",
            "sweep.confirm_seeds=1", f"sweep.storage={storage or PG}", f"sweep.study_name={name}",
            "sweep.launcher=slurm", "sweep.slurm.poll_s=1", "sweep.slurm.mem_gb=1.5", *extra]


def _squeue_names():
    if shutil.which("squeue") is None:
        return []
    return subprocess.run(["squeue", "-h", "-o", "%j"], capture_output=True, text=True).stdout.split()


def test_sqlite_under_slurm_exits_at_once_without_a_job(tmp_path):
    before = _squeue_names()
    res = subprocess.run(_cmd(tmp_path, tracking="http://127.0.0.1:9", storage=f"sqlite:///{tmp_path}/o.db"),
                         cwd=tmp_path, capture_output=True, text=True, timeout=60)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2, res.stderr[-2000:]
    # at once: before the data is built (its cache) or the unreachable tracking server is tried
    assert not (tmp_path / "cache").exists() and "127.0.0.1:9" not in res.stderr, res.stderr[-2000:]
    assert lines[-1].startswith("error: sweep.storage=") and "PostgreSQL" in lines[-1], res.stderr[-2000:]
    assert "Traceback" not in res.stderr and not (tmp_path / "o.db").exists()
    assert _squeue_names() == before  # nothing submitted


# --------------------------------------------------------------------------------------------
# On the one-node cluster
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """An MLflow tracking server on loopback, as jobs on a cluster would reach it."""
    if not (CLUSTER and PG):
        pytest.skip("needs the SLURM cluster and PostgreSQL")
    root = tmp_path_factory.mktemp("mlflow-server")
    port = free_port()
    log = open(root / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "mlflow", "server", "--backend-store-uri",
                             f"sqlite:///{root}/mlflow.db", "--default-artifact-root", str(root / "artifacts"),
                             "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                            stdout=log, stderr=subprocess.STDOUT,
                            # no job runner (8 huey consumers): the studies here run no MLflow jobs
                            env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    url = f"http://127.0.0.1:{port}"
    if not wait_for_health(url):
        proc.kill()
        pytest.fail(f"the MLflow server did not start: {(root / 'server.log').read_text()[-2000:]}")
    yield url
    proc.terminate()
    proc.wait(30)


def _run(cmd, cwd, timeout=500):
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                         env={**os.environ, "SNNSTUDY_CACHE_DIR": str(Path(cwd) / "cache")})
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    return res


def _study(name):
    return optuna.load_study(study_name=name, storage=PG)


def _parent(uri, name):
    c = MlflowClient(uri)
    exp = c.get_experiment_by_name("study-event_encoding")
    runs = c.search_runs([exp.experiment_id], filter_string=f"tags.`snnstudy.study` = '{name}'")
    return c, exp, [r for r in runs if r.data.tags.get("snnstudy.kind") == "study"][0]


def _rate(study, t0: float) -> tuple[float, float, float]:
    """(seconds from the command's start to the jobs' submission (0 for local workers), and to
    the first trial's start; trials per hour from the command's start to the last trial's end)."""
    trials = [t for t in study.trials if t.datetime_start and t.datetime_complete]
    first = min(t.datetime_start for t in trials).timestamp()
    last = max(t.datetime_complete for t in trials).timestamp()
    submitted = study.user_attrs.get(SLURM_SUBMITTED_ATTR, t0)
    return submitted - t0, first - t0, 3600 * len(trials) / max(1e-9, last - t0)


@needs_cluster
def test_a_job_array_study_collected_by_a_second_invocation(tmp_path, mlflow_server, capsys):
    name = f"slurm{os.getpid()}"
    # the grid: the 4 points of the space, each once; no pruner: every trial completes (a verdict)
    cmd = _cmd(tmp_path, "sweep.n_trials=4", "sweep.n_workers=2", "sweep.sampler=grid", "sweep.pruner=none",
               tracking=mlflow_server, name=name)
    t0, started = time.monotonic(), time.time()
    first = _run([*cmd, "sweep.slurm.wait=false"], tmp_path)
    assert time.monotonic() - t0 < 120 and "not waiting" in first.stdout  # returned at once
    assert "submitted 2 SLURM job(s) as array" in first.stdout and "squeue -j" in first.stdout
    second = _run(cmd, tmp_path)  # collects the running jobs, then confirms
    assert "of an earlier invocation still queued or running" in second.stdout or \
        "submitted" not in second.stdout
    study = _study(name)
    done = [t for t in study.trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(done) == 4 and not [t for t in study.trials if t.state == TrialState.RUNNING]
    assert len({tuple(sorted(t.params.items())) for t in done}) == 4  # distinct points
    jobs = {t.user_attrs[SLURM_JOB_ATTR] for t in done}
    array = next(iter(jobs)).split("_")[0]
    logs = sorted(p.name for p in tmp_path.glob(f"outputs/*/*/slurm/{array}_*"))
    assert logs == [f"{array}_0", f"{array}_1"], logs  # 2 array tasks
    c, _, parent = _parent(mlflow_server, name)
    assert "verdict/val/delta_mean" in parent.data.metrics and "snnstudy.verdict" in parent.data.tags
    assert any(k.startswith("confirm/") for k in parent.data.metrics)
    submit_s, wait_s, per_hour = _rate(study, started)
    with capsys.disabled():  # from the command's start (2 workers, 4 tiny trials, this machine)
        print(f"\n[launchers] slurm: submitted after {submit_s:.1f} s, first trial after {wait_s:.1f} s, "
              f"{per_hour:.0f} trials/h (command start to last trial end; confirmation not counted)")


@needs_cluster
def test_scancel_of_one_task_requeues_its_trial(tmp_path, mlflow_server):
    name = f"scancel{os.getpid()}"
    cmd = _cmd(tmp_path, "sweep.n_trials=4", "sweep.n_workers=2", "sweep.confirm_seeds=0", "train.epochs=4",
               "sweep.pruner=none", tracking=mlflow_server, name=name)
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "SNNSTUDY_CACHE_DIR": str(tmp_path / "cache")})
    victim = None
    deadline = time.monotonic() + 300
    while victim is None and time.monotonic() < deadline:
        time.sleep(2)
        try:
            running = _study(name).get_trials(states=(TrialState.RUNNING,))
        except KeyError:
            continue
        started = [t for t in running if SLURM_JOB_ATTR in t.user_attrs and
                   time.time() - t.datetime_start.timestamp() > 5]
        if started:
            victim = started[0]
    assert victim is not None, "no trial started under SLURM"
    subprocess.run(["scancel", victim.user_attrs[SLURM_JOB_ATTR]], check=True)
    out, err = proc.communicate(timeout=500)
    assert proc.returncode == 0, out[-2000:] + err[-3000:]
    trials = _study(name).trials
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    cut = trials[victim.number]
    assert cut.state == TrialState.FAIL and cut.user_attrs.get(INTERRUPTED_ATTR)
    assert [t for t in trials if t.user_attrs.get(RETRY_OF_ATTR) == victim.number]  # re-run with its params
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 4 and [t.number for t in trials] == list(range(len(trials)))  # every number accounted for
    c, exp, parent = _parent(mlflow_server, name)
    left = c.search_runs([exp.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{parent.info.run_id}' "
                                                             "and attributes.status = 'RUNNING'")
    assert not left and parent.info.status == "FINISHED"


@needs_cluster
def test_a_job_at_its_time_limit_requeues_its_trial(tmp_path, mlflow_server):
    name = f"limit{os.getpid()}"
    # one long trial in a 2-minute job warned 30 s ahead. SLURM may warn up to 60 s early, so the
    # warning comes 30 to 90 s in, after the trial started (a 1-minute job could be warned at once,
    # before the worker asked for its trial, which then stays WAITING). 200 epochs once finished
    # inside 90 s on a fast CI machine: 20000 take 30 minutes at the 0.09 s an epoch measured here
    cmd = _cmd(tmp_path, "sweep.n_trials=1", "sweep.n_workers=1", "train.epochs=20000", "sweep.pruner=none",
               "sweep.slurm.time_min=2", "sweep.slurm.signal_delay_s=30", "sweep.slurm.wait=false",
               tracking=mlflow_server, name=name)
    res = _run(cmd, tmp_path)
    array = res.stdout.split("as array ", 1)[1].split()[0]
    deadline = time.monotonic() + 300
    while launch.queued([array]) and time.monotonic() < deadline:
        time.sleep(2)
    assert not launch.queued([array]), "the job outlived its time limit by 3 minutes"
    trials = _study(name).trials
    assert trials[0].state == TrialState.FAIL and trials[0].user_attrs.get(INTERRUPTED_ATTR), trials[0]
    assert any(t.state == TrialState.WAITING and t.user_attrs.get(RETRY_OF_ATTR) == 0 for t in trials)
    log = "\n".join(p.read_text() for p in tmp_path.glob(f"outputs/*/*/slurm/{array}*/*_log.*"))
    assert "stopped by SIGUSR2" in log or "stopped by SIGTERM" in log, log[-2000:]
