"""What a user or an attacker trips over, met as they would meet it: one line, never a hang."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from snnstudy.data import load_dataset
from snnstudy.data.sources import source_defaults

DATA = Path(__file__).parent / "data"


def _cli(args, cwd, timeout=120):
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def test_an_unknown_top_level_key_is_refused_like_a_nested_one(tmp_path):
    res = _cli(["snnstudy", "+foo_bar=1", "--cfg", "job"], tmp_path)
    assert res.returncode == 2 and res.stdout == ""
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("error: foo_bar=1: no such top-level key") and "'train'" in line


def test_a_space_of_only_invalid_values_stops_before_any_trial(tmp_path):
    start = time.monotonic()
    res = _cli(["snnstudy", "+sweep=depth_encoding", "~sweep.params", "+sweep.params={encoding.dt_ms: 'choice(0, -1)'}",
                f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"], tmp_path)
    assert res.returncode == 2, res.stderr[-2000:]
    assert res.stderr.strip().splitlines()[-1] == "error: sweep.params.encoding.dt_ms='0': must be > 0"
    assert not (tmp_path / "optuna.db").exists() and time.monotonic() - start < 60


def test_a_fifo_named_like_a_recording_is_skipped_and_named(tmp_path):
    root = tmp_path / "utd"
    root.mkdir()
    for f in ("a1_s1_t1_depth.mat", "a8_s1_t3_depth.mat"):
        shutil.copy(DATA / "utd_mhad" / f, root / f)
    os.mkfifo(root / "a2_s1_t1_depth.mat")
    cfg = {**source_defaults("utd_mhad"), "root": str(root), "test_subjects": [4], "val_subjects": []}
    start = time.monotonic()
    split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert time.monotonic() - start < 10
    assert len(split.train) == 2
    (line,) = split.skipped
    assert line.startswith(str(root / "a2_s1_t1_depth.mat")) and "not a regular file" in line
    res = _cli(["snnstudy.data", "inspect", str(root / "a2_s1_t1_depth.mat")], tmp_path, timeout=10)
    assert res.returncode == 2 and "not a regular file" in res.stderr


def test_inspect_into_a_closed_pipe_exits_quietly(tmp_path):
    shell = (f"{sys.executable} -m snnstudy.data inspect {DATA / 'aedat2_dvs128' / 'alex_walking_again.aedat'} | head -1;"
             " echo rc=${PIPESTATUS[0]}")
    res = subprocess.run(["bash", "-c", shell], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.stdout.splitlines() == ["{", "rc=0"] and "Traceback" not in res.stderr, res.stderr[-2000:]


def test_a_local_folder_named_snnstudy_is_named_as_the_cause(tmp_path):
    (tmp_path / "snnstudy").mkdir()
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}  # as if the folder were the working directory's
    for module in ("snnstudy", "snnstudy.data"):
        res = subprocess.run([sys.executable, "-m", module, "--help"], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=60)
        if res.returncode == 0:
            pytest.skip("this install is not hidden by a namespace folder (a regular site-packages install)")
        (line,) = res.stderr.strip().splitlines()
        assert line == f"error: {tmp_path / 'snnstudy'} hides the installed snnstudy package (Python imports that " \
                       "folder instead); run from another folder, or rename it"


def test_inspect_says_where_the_sensor_size_comes_from(tmp_path):
    """An AEDAT 3.1 file whose #Source names no known camera: the size is a lower bound from the
    events, and inspect says so; --sensor-size gives the real one (and is checked)."""
    import json

    from snnstudy.data.__main__ import inspect

    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "aedat31_thirdparty" / "aedat2_led.aedat"
    if not shared.exists():
        pytest.skip(f"{shared} is absent (the shared sample data)")
    out = inspect(shared)
    assert out["size_from"].startswith("events: the largest coordinate + 1, a lower bound")
    given = inspect(shared, sensor_size=(128, 128))
    assert (given["width"], given["height"]) == (128, 128) and given["size_from"].startswith("given")
    res = _cli(["snnstudy.data", "inspect", str(shared), "--sensor-size", "128,128"], tmp_path)
    assert res.returncode == 0 and json.loads(res.stdout)["height"] == 128
    res = _cli(["snnstudy.data", "inspect", str(shared), "--sensor-size", "16,16"], tmp_path)
    assert res.returncode == 2 and "exceed the sensor size 16x16" in res.stderr
    dvs128 = inspect(DATA / "aedat2_dvs128" / "alex_walking_again.aedat")
    assert dvs128["size_from"].startswith("DVS128") and (dvs128["width"], dvs128["height"]) == (128, 128)


def _declaring_mat(path: Path, frames: int) -> Path:
    """A 2 KB MAT v7.3 (HDF5) file declaring a (frames, 640, 480) uint16 depth video, never written."""
    import h5py

    with h5py.File(path, "w", userblock_size=512) as h:
        h.create_dataset("d_depth", shape=(frames, 640, 480), dtype="uint16", chunks=(1, 640, 480))
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file".ljust(116, b" ") + bytes(8) + b"\x00\x02IM")
    return path


@pytest.mark.parametrize("frames", [40000, 5000], ids=["22.9 GiB", "2.9 GiB"])
def test_a_mat_file_declaring_more_than_it_holds_is_skipped_before_any_allocation(tmp_path, frames):
    import resource

    root = tmp_path / "utd"
    root.mkdir()
    for f in ("a1_s1_t1_depth.mat", "a8_s1_t3_depth.mat"):
        shutil.copy(DATA / "utd_mhad" / f, root / f)
    bomb = _declaring_mat(root / "a2_s1_t1_depth.mat", frames)
    assert bomb.stat().st_size < 4096
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cfg = {**source_defaults("utd_mhad"), "root": str(root), "test_subjects": [4], "val_subjects": [],
           "on_error": "skip"}
    split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert len(split.train) == 2
    (line,) = split.skipped
    assert line.startswith(str(bomb)) and "declares" in line
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 1024  # the declared 2.9-22.9 GiB were never allocated
    res = _cli(["snnstudy.data", "inspect", str(bomb)], tmp_path)
    assert res.returncode == 2 and "declares" in res.stderr and str(bomb) in res.stderr


def test_a_data_root_that_is_a_symlink_loop_is_named_as_one(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "loop")
    cfg = {**source_defaults("utd_mhad"), "root": str(loop)}
    with pytest.raises(FileNotFoundError, match="is a symbolic link that leads nowhere"):
        load_dataset(cfg, tmp_path / "cache", progress=False)


def test_many_bad_files_are_counted_not_listed_line_by_line(tmp_path, caplog):
    import logging

    root = tmp_path / "utd"
    root.mkdir()
    shutil.copy(DATA / "utd_mhad" / "a1_s1_t1_depth.mat", root / "a1_s1_t1_depth.mat")
    for t in range(1, 5):
        for a in range(2, 12):
            (root / f"a{a}_s1_t{t}_depth.mat").write_bytes(b"not a mat file")
    cfg = {**source_defaults("utd_mhad"), "root": str(root), "test_subjects": [4], "val_subjects": []}
    with caplog.at_level(logging.WARNING):
        split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert len(split.skipped) == 40 and len(split.train) == 1
    lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len([m for m in lines if m.startswith("skipping ")]) == 5
    assert any("counted, not shown one by one" in m for m in lines) and len(lines) <= 8


# --------------------------------------------------------------------------------------------
# Store faults under a study: one line naming the store, the trial queued again, exit non-zero
# --------------------------------------------------------------------------------------------


def test_store_faults_are_told_apart_from_a_trials_own_errors():
    import sqlite3

    from snnstudy.data.readers.errors import DataFormatError
    from snnstudy.errors import ConfigError, store_fault

    def raised(exc, cause=None):
        try:
            try:
                raise cause if cause is not None else exc
            except BaseException as inner:
                if cause is None:
                    raise
                raise exc from inner
        except BaseException as caught:
            return caught

    import sqlalchemy.exc

    assert store_fault(raised(OSError(28, "No space left on device"))) == "disk"
    assert store_fault(raised(OSError(30, "Read-only file system"))) == "disk"
    assert store_fault(raised(sqlalchemy.exc.OperationalError("INSERT", {}, sqlite3.OperationalError(
        "no such table: trials")))) == "store"
    assert store_fault(raised(RuntimeError("API request to http://h:5000/api/2.0/mlflow/runs/create failed with "
                                           "exception ... Max retries exceeded"))) == "store"
    assert store_fault(raised(ValueError("x"), sqlite3.DatabaseError("file is not a database"))) == "store"
    for own in (ValueError("topology.pool1=2: leaves a zero-size map"), ConfigError("train.lr", -1, "> 0"),
                DataFormatError("a.aedat", "truncated"), FileNotFoundError(2, "No such file", "a.mat"),
                RuntimeError("loss is NaN")):
        assert store_fault(raised(own)) is None, own


def _study_cmd(root, *extra):
    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import TINY_DATA

    return [sys.executable, "-m", "snnstudy", "+sweep=event_encoding", *TINY_DATA, "train.epochs=3",
            f"tracking.uri=sqlite:///{root}/mlflow.db", f"cache_dir={root}/cache", "~sweep.params",
            "+sweep.params={encoding.dt_ms: 'choice(10, 20)', encoding.sample_ms: 'choice(200, 300)'}",
            "sweep.confirm_seeds=1", "sweep.pruner=none", "sweep.n_trials=6", *extra]


def _delete_mid_study(root, victim: Path, *extra):
    """Start a study, delete ``victim`` once its first trial has finished, return the result."""
    import optuna

    proc = subprocess.Popen(_study_cmd(root, *extra), cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(1)
        try:
            study = optuna.load_study(study_name="event_encoding", storage=f"sqlite:///{root}/optuna.db")
        except Exception:
            continue
        if any(t.state.is_finished() for t in study.trials):
            break
    assert proc.poll() is None, "the study ended before a trial finished"
    victim.unlink()
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


@pytest.mark.parametrize("store, key, workers", [("optuna.db", "sweep.storage", 1), ("mlflow.db", "tracking.uri", 1),
                                                  ("optuna.db", "sweep.storage", 2)])
def test_a_store_deleted_mid_study_stops_it_with_one_line_and_a_failure_status(tmp_path, store, key, workers):
    """In the main process (1 worker) or in spawned workers (2), which stop the others."""
    code, out, err = _delete_mid_study(tmp_path, tmp_path / store, f"sweep.n_workers={workers}")
    last = err.strip().splitlines()[-1]
    assert code == 1, (code, out[-1500:], err[-2500:])
    assert last.startswith("error: study event_encoding stopped:") and f"{key}=sqlite:///" in last, last
    assert "gone" in last or "no such table" in last, last  # the file checked, or a fresh connection's own words
    assert "exceeding max length" not in last, last
    assert " done " not in out and "Traceback" not in err, err[-2500:]


def test_a_corrupt_study_storage_stops_at_once_with_one_line(tmp_path):
    (tmp_path / "optuna.db").write_bytes(b"this is not a database" * 100)
    t0 = time.monotonic()
    res = subprocess.run(_study_cmd(tmp_path), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and time.monotonic() - t0 < 60, res.stderr[-2000:]
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("error: sweep.storage=sqlite:///") and "Traceback" not in res.stderr, res.stderr[-2000:]


@pytest.mark.skipif(not shutil.which("runuser") or not list(Path("/usr/lib/postgresql").glob("*/bin/postgres")),
                    reason="needs a PostgreSQL server binary (.ci/postgres.sh installs one) and runuser")
def test_postgres_stopped_mid_study_ends_with_one_line_and_the_trial_is_rerun_on_resume(tmp_path):
    import optuna

    repo = Path(__file__).resolve().parents[1]
    started = subprocess.run(["bash", str(repo / ".ci" / "postgres.sh")], capture_output=True, text=True, timeout=120)
    url = started.stdout.strip()
    if not url:
        pytest.skip(f"no private PostgreSQL could be started: {started.stderr[-300:]}")
    data = started.stderr.split("running in ", 1)[1].split()[0] + "/data"
    pg_ctl = sorted(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl"))[-1]

    def server(action):  # restart: a stopped server starts again with its own options (port, socket)
        extra = ["-m", "immediate"] if action == "stop" else ["-l", f"{data}/../server.log"]
        subprocess.run(["runuser", "-u", "postgres", "--", str(pg_ctl), "-D", data, "-w", *extra, action],
                       capture_output=True, timeout=60)

    try:
        cmd = _study_cmd(tmp_path, f"sweep.storage={url}")
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(1)
            try:
                trials = optuna.load_study(study_name="event_encoding", storage=url).trials
            except Exception:
                continue
            if any(t.state.is_finished() for t in trials) and any(t.state.name == "RUNNING" for t in trials):
                break
        server("stop")
        out, err = proc.communicate(timeout=300)
        last = err.strip().splitlines()[-1]
        assert proc.returncode == 1 and last.startswith("error: study event_encoding stopped: the Optuna storage "
                                                         "sweep.storage=postgresql+psycopg2://"), err[-2500:]
        assert "Traceback" not in err and url.split(":")[2].split("@")[0] not in err  # no password either
        server("restart")
        res = subprocess.run([*cmd, "sweep.grace_s=2", "sweep.heartbeat_s=1"], cwd=tmp_path, capture_output=True,
                             text=True, timeout=400)
        assert res.returncode == 0, res.stderr[-2500:]
        trials = optuna.load_study(study_name="event_encoding", storage=url).trials
        assert not [t for t in trials if t.state.name == "RUNNING"]
        assert sum(t.state.name in ("COMPLETE", "PRUNED") for t in trials) == 6  # nothing lost, none extra
    finally:
        server("stop")


def test_a_window_far_beyond_every_recording_is_refused_before_training(tmp_path):
    """encoding.sample_ms=60000 on 300 ms recordings once padded 99.5% of every input (12 GB)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import TINY_DATA

    from snnstudy.encoding import check_window
    from snnstudy.errors import ConfigError

    assert check_window(300, [300, 250], 10) is None
    assert "longer than every recording" in check_window(600, [300, 250], 2**20)
    with pytest.raises(ConfigError, match=r"encoding\.sample_ms.*200x the longest recording \(300 ms\).*100% of"):
        check_window(60000, [300, 250], 2**20)
    res = subprocess.run([sys.executable, "-m", "snnstudy", *TINY_DATA, "encoding.sample_ms=60000",
                          f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    assert res.stderr.strip().splitlines()[-1].startswith("error: encoding.sample_ms=60000.0: 200x the longest")


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB file system of its own (tmpfs), mounted read-write or read-only; skips without
    the privilege to mount."""
    mounts = []

    def make(name, size="3m", read_only=False):
        where = tmp_path / name
        where.mkdir()
        opts = f"size={size}" + (",ro" if read_only else "")
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True, text=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a small tmpfs here: {res.stderr.strip()[:200]}")
        mounts.append(where)
        return where

    yield make
    for where in mounts:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.mark.parametrize("case", ["cache", "outputs", "read-only"])
def test_a_full_or_read_only_disk_ends_with_one_line_naming_the_path(tmp_path, small_disk, case):
    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import TINY_DATA

    cwd, cache = tmp_path, tmp_path / "cache"
    if case == "cache":
        cache = small_disk("cache", size="1m")
    else:
        cwd = small_disk("work", read_only=case == "read-only")
        cache.mkdir()
    tracking = f"sqlite:///{tmp_path}/mlflow.db" if case == "cache" else f"sqlite:///{cwd}/mlflow.db"
    res = subprocess.run([sys.executable, "-m", "snnstudy", *TINY_DATA, f"cache_dir={cache}",
                          f"tracking.uri={tracking}"], cwd=cwd, capture_output=True, text=True, timeout=300)
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr[-3000:]
    expect = {"cache": f"no space left on the device: cannot write {cache}/",
              "outputs": "no space left on the device:",
              "read-only": "error: the file system is read-only"}[case]
    assert expect in last, last


# --------------------------------------------------------------------------------------------
# Model files (checkpoints, a run's config.yaml, MLflow model pickles): no code run from them,
# what they allocate bounded by what they hold, one line naming the file and key
# --------------------------------------------------------------------------------------------

CUBA = {"name": "cuba", "threshold": 1.25, "current_decay": 0.25, "voltage_decay": 0.03, "tau_grad": 0.03,
        "scale_grad": 3.0, "dropout": 0.0, "norm": "none", "mode": "float"}
TINY_NET = {"conv1": {"channels": 2, "kernel": 3}, "conv2": {"channels": 2, "kernel": 3}, "dense": 4}


def _checkpoint(path, neuron=None, topology=None, shape=(2, 8, 8, 4), state_dict=None, **entries):
    """A model.pt as save_checkpoint writes it; its weights those of ``neuron`` (less any module it
    names) and ``topology`` unless ``state_dict`` is given."""
    import torch

    from snnstudy import arms

    neuron, topology = neuron or CUBA, topology or TINY_NET
    if state_dict is None:
        own = {**{k: v for k, v in neuron.items() if k != "module"}, "name": neuron["name"].rpartition(":")[2]}
        cfg = {"arm": {"name": "event"}, "neuron": own, "topology": topology}
        state_dict = arms.build_model(cfg, [shape], 2).state_dict()
    torch.save({"arm": "event", "input_shapes": [list(shape)], "classes": ["a", "b"],
                "encoding": {"dt_ms": 1.0, "sample_ms": 4.0}, "neuron": neuron, "topology": topology,
                "state_dict": state_dict, **entries}, path)
    return path


def _planted_module(tmp_path, monkeypatch):
    """A module next to the model file that leaves a marker when imported, on sys.path (as the
    working folder is for ``python -m``)."""
    import uuid

    name = f"planted_{uuid.uuid4().hex[:8]}"
    marker = tmp_path / "ran"
    (tmp_path / f"{name}.py").write_text(f"open({str(marker)!r}, 'w').write('imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return name, marker


@pytest.mark.parametrize("how", ["module", "name"])
def test_a_checkpoint_naming_a_plugin_module_is_refused_and_nothing_is_imported(tmp_path, monkeypatch, how):
    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    name, marker = _planted_module(tmp_path, monkeypatch)
    neuron = {**CUBA, "module": name} if how == "module" else {**CUBA, "name": f"{name}:cuba"}
    path = _checkpoint(tmp_path / "model.pt", neuron=neuron)
    key = "neuron.module" if how == "module" else "neuron.name"
    with pytest.raises(DataFormatError, match=rf"^{path}: {key}='{name}': a file may not load code.*import {name}"):
        arms.model_from_checkpoint(path)
    assert not marker.exists() and name not in sys.modules


def test_a_runs_config_artifact_naming_a_plugin_module_is_refused(tmp_path, monkeypatch):
    """arms.load_model builds from the run's config.yaml: a neuron.module there is not imported."""
    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    name, marker = _planted_module(tmp_path, monkeypatch)
    run, uri = _run_with_config(tmp_path, monkeypatch, RUN_CONFIG.replace("name: cuba,", f"name: cuba, module: {name},"))
    with pytest.raises(DataFormatError, match=rf"^runs:/{run}/config.yaml: neuron.module='{name}': a file may not"):
        arms.load_model(run, uri)
    assert not marker.exists() and name not in sys.modules


RUN_CONFIG = ("arm: {name: event}\nneuron: {name: cuba, threshold: 1.25, current_decay: 0.25, voltage_decay: 0.03, "
              "tau_grad: 0.03, scale_grad: 3.0, dropout: 0.0, norm: none, mode: float}\n"
              "topology: {conv1: {channels: 2, kernel: 3}, conv2: {channels: 2, kernel: 3}, dense: 4}\n")


def _run_with_config(tmp_path, monkeypatch, config: str):
    """A run in a file store whose artifacts are ``config`` as its config.yaml and a model.pt of
    the network RUN_CONFIG describes: (run id, tracking uri)."""
    from mlflow.tracking import MlflowClient

    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    uri = (tmp_path / "mlruns").as_uri()
    c = MlflowClient(uri)
    run = c.create_run(c.create_experiment("x")).info.run_id
    art = tmp_path / "art"
    art.mkdir()
    (art / "config.yaml").write_text(config)
    _checkpoint(art / "model.pt")
    c.log_artifact(run, str(art / "config.yaml"))
    c.log_artifact(run, str(art / "model.pt"))
    return run, uri


@pytest.mark.parametrize("config, expect", [
    ("- arm\n- neuron\n", r"not a mapping of config sections \(a YAML list\)"),
    ("just text\n", r"not a mapping of config sections \(a YAML str\)"),
    (RUN_CONFIG.replace("arm: {name: event}\n", ""), r"arm: missing"),
    (RUN_CONFIG.replace("arm: {name: event}", "arm: event"), r"arm: a str, not a mapping"),
    (RUN_CONFIG.replace("arm: {name: event}", "arm: {name: [event]}"), r"arm.name: must be the arm's name"),
    (RUN_CONFIG.replace("arm: {name: event}", "arm: {name: depth}"), r"arm.name='depth', but model.pt has arm='event'"),
    ("a: &x [1, 1]\nb: [*x, *x]\n" + RUN_CONFIG, r"line 2: a YAML alias \(\*x\)"),  # aliases expand without bound
    ("arm: {name: event\n", r"line \d+: not YAML"),
])
def test_a_runs_config_artifact_that_is_no_run_config_gets_one_line_naming_it_and_the_key(
        tmp_path, monkeypatch, config, expect):
    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    run, uri = _run_with_config(tmp_path, monkeypatch, config)
    with pytest.raises(DataFormatError, match=rf"^runs:/{run}/config.yaml: {expect}") as got:
        arms.load_model(run, uri)
    assert "\n" not in str(got.value)


def test_a_runs_plain_config_artifact_loads(tmp_path, monkeypatch):
    from snnstudy import arms

    run, uri = _run_with_config(tmp_path, monkeypatch, RUN_CONFIG)
    assert arms.load_model(run, uri).classes == ["a", "b"]


def test_a_checkpoint_of_a_plugin_the_user_loaded_still_loads(tmp_path):
    """Trust is the user's: once their own code imported the plugin, a checkpoint naming it loads."""
    sys.path.insert(0, str(Path(__file__).parent))
    import toy_plugins

    from snnstudy import arms

    neuron = {"name": "toy_if", "module": "toy_plugins", "threshold": 1.0, "decay": 0.8, "dropout": 0.0,
              "norm": "none", "mode": "float"}
    path = _checkpoint(tmp_path / "model.pt", neuron=neuron)
    model = arms.model_from_checkpoint(path)
    assert any(isinstance(m, toy_plugins.LeakyIntegrateAndFire) for m in model.modules())


def test_a_checkpoint_declaring_a_huge_layer_is_refused_before_any_is_allocated(tmp_path):
    """topology.dense=1e8 over a tiny network's weights: once SCNN allocated 3 TB (a RuntimeError
    with no file named), or at 1e5 3 GB, before load_state_dict looked at the weights."""
    import torch

    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    weights = torch.load(_checkpoint(tmp_path / "small.pt"), weights_only=True)["state_dict"]
    path = _checkpoint(tmp_path / "model.pt", topology={**TINY_NET, "dense": 10**8}, state_dict=weights)
    with pytest.raises(DataFormatError, match=rf"^{path}: state_dict\['head.dense1.weight'\] is \(4, 128\), but "
                                              r"the network .* has \(100000000, 128\)"):
        arms.model_from_checkpoint(path)


def test_weights_that_are_views_of_a_few_bytes_are_refused(tmp_path):
    """An expanded (stride 0) tensor of 80 MB whose storage is 4 bytes, in a file of 2 KB."""
    import torch

    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    topology = {**TINY_NET, "dense": 10**4}
    shapes = {"features.conv1.weight": (2, 2, 3, 3), "features.conv2.weight": (2, 2, 3, 3),
              "head.dense1.weight": (10**4, 2 * 32 * 32), "head.dense2.weight": (2, 10**4)}
    views = {k: torch.zeros(1).expand(s) for k, s in shapes.items()}
    path = _checkpoint(tmp_path / "model.pt", topology=topology, shape=(2, 32, 32, 4), state_dict=views)
    assert path.stat().st_size < 4096
    with pytest.raises(DataFormatError, match=rf"^{path}: its state_dict claims \d+ bytes of weights \(81920000 in "
                                              r"state_dict\['head.dense1.weight'\]\), more than the file's"):
        arms.model_from_checkpoint(path)


def test_a_checkpoint_with_compressed_records_is_refused_before_they_are_inflated(tmp_path):
    import zipfile

    import torch

    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    weights = arms.build_model({"arm": {"name": "event"}, "neuron": CUBA, "topology": {**TINY_NET, "dense": 512}},
                               [(2, 32, 32, 4)], 2).state_dict()
    plain = _checkpoint(tmp_path / "plain.pt", topology={**TINY_NET, "dense": 512}, shape=(2, 32, 32, 4),
                        state_dict={k: torch.zeros_like(v) for k, v in weights.items()})
    packed = tmp_path / "packed.pt"
    with zipfile.ZipFile(plain) as z, zipfile.ZipFile(packed, "w", zipfile.ZIP_DEFLATED) as out:
        for info in z.infolist():
            out.writestr(info.filename, z.read(info))
    assert packed.stat().st_size * 10 < plain.stat().st_size  # 4 MB of weights
    with pytest.raises(DataFormatError, match=rf"^{packed}: cannot read checkpoint: its record .* is compressed"):
        arms.load_checkpoint(packed)
    legacy = tmp_path / "legacy.pt"
    torch.save(torch.load(plain, weights_only=True), legacy, _use_new_zipfile_serialization=False)
    with pytest.raises(DataFormatError, match=rf"^{legacy}: cannot read checkpoint: not the zip file torch.save"):
        arms.load_checkpoint(legacy)


@pytest.mark.parametrize("entries, expect", [
    ({"input_shapes": [[2, 8, 8]]}, "input_shapes must be a list of"),
    ({"input_shapes": [[2, 8, 8, 4], [1, 8, 8, 4]]}, "does not describe a network: ValueError: input_shapes has 2"),
    ({"classes": "ab"}, "classes must be a non-empty list"),
    ({"topology": {**TINY_NET, "conv2": {"channels": 2, "kernel": 0}}}, "does not describe a network: ValueError"),
    ({"topology": [1, 2]}, "its topology is a list, not a mapping"),
    ({"neuron": {**CUBA, "threshold": -1.0}}, r"does not describe a network: ConfigError: neuron.threshold=-1.0"),
    ({"state_dict": {"features.conv1.weight": 1}}, "its state_dict is not a mapping of tensors"),
])
def test_a_checkpoint_with_wrong_entries_gets_one_line_naming_it(tmp_path, entries, expect):
    import torch

    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    path = _checkpoint(tmp_path / "model.pt")
    torch.save({**torch.load(path, weights_only=True), **entries}, path)
    with pytest.raises(DataFormatError, match=rf"^{path}: {expect}") as err:
        arms.model_from_checkpoint(path)
    assert "\n" not in str(err.value)


def test_weights_of_another_shape_get_one_line_naming_the_file_and_key(tmp_path):
    """Once load_state_dict's multi-line RuntimeError, naming no file."""
    import torch

    from snnstudy import arms
    from snnstudy.data.readers import DataFormatError

    path = _checkpoint(tmp_path / "model.pt")
    ckpt = torch.load(path, weights_only=True)
    ckpt["state_dict"]["features.conv2.weight"] = torch.zeros(2, 2, 5, 5)
    ckpt["state_dict"]["extra.weight"] = torch.zeros(1)
    torch.save(ckpt, path)
    with pytest.raises(DataFormatError, match=rf"^{path}: state_dict\['features.conv2.weight'\] is \(2, 2, 5, 5\)"):
        arms.model_from_checkpoint(path)
    del ckpt["state_dict"]["extra.weight"], ckpt["state_dict"]["features.conv1.weight"]
    ckpt["state_dict"]["features.conv2.weight"] = torch.zeros(2, 2, 3, 3)
    torch.save(ckpt, path)
    with pytest.raises(DataFormatError, match=r"state_dict\['features.conv1.weight'\] is missing"):
        arms.model_from_checkpoint(path)


@pytest.mark.parametrize("opcodes", [
    b"\x80\x02ctorch.nn.modules.linear\nLinear\nM\xd0\x07M\xd0\x07\x86R.",  # REDUCE: Linear(2000, 2000)
    b"(I2000\nI2000\nitorch.nn.modules.linear\nLinear\n.",  # INST (protocol 0)
    b"(ctorch.nn.modules.linear\nLinear\nM\xd0\x07M\xd0\x07o.",  # OBJ (protocol 1)
    b"\x80\x02ctorch.nn.modules.linear\nLinear\nM\xd0\x07M\xd0\x07\x86\x81.",  # NEWOBJ with arguments
])
def test_a_model_pickle_cannot_construct_a_module_with_sizes_it_chose(opcodes):
    """A pickled network's modules are restored (cls.__new__, then their state); a pickle that
    calls a module class instead ran its __init__: 49 bytes built nn.Linear(30000, 30000), 3.6 GB."""
    import pickle

    from snnstudy import model_pickle

    with pytest.raises(pickle.UnpicklingError, match=r"^this model file calls torch\.nn\.modules\.linear\.Linear "
                                                     r"with arguments it chose"):
        model_pickle.loads(opcodes)
