"""Tracking pieces on their own: run names, the summary, store creation under concurrency, the
log redaction, progress lines, the model pickle's allow-list and model registration."""

import io
import logging
import os
import pickle
import subprocess
import sys
import time

import mlflow
import numpy as np
import pytest
import torch
from conftest import REPO, trained_scnn
from mlflow.tracking import MlflowClient

from snnstudy import model_pickle, progress, records, redact, tracking
from snnstudy.model import CubaParams

# Every password form the redaction covers, each with the same secret.
PASSWORD_FORMS = [
    "postgresql+psycopg2://u:s3cret@127.0.0.1:1/db",
    "postgresql://:s3cret@127.0.0.1/db",
    "postgresql://u@127.0.0.1:9/db?password=s3cret",
    "host=127.0.0.1 password=s3cret dbname=x",
]


def test_run_name_says_what_differs():
    overrides = ["arm=event", "+debug=smoke", "train.lr=0.02", "tracking.uri=sqlite:///x.db", "data=synthetic",
                 "cache_dir=/c", "~train.grad_clip"]
    assert tracking.run_name("event", "synthetic", overrides) == \
        "event · synthetic · debug=smoke train.lr=0.02 ~train.grad_clip"
    assert tracking.run_name("depth", "synthetic") == "depth · synthetic"
    many = tracking.run_name("event", "synthetic", [f"train.k{i}={i * 1000}" for i in range(40)], limit=80)
    assert len(many) <= 80 and many.endswith("more)") and "train.k0=0" in many
    shown = many.count("train.k")
    assert f"(+{40 - shown} more)" in many
    assert tracking.trial_run_name("depth_encoding", 7) == "depth_encoding #7"


@pytest.mark.parametrize("form", PASSWORD_FORMS)
def test_run_name_and_summary_mask_passwords(form):
    name = tracking.run_name("event", "synthetic", [f"+note={form}"])
    assert "s3cret" not in name and "note=" in name
    lines = tracking.summary_lines("t", [form], "/tmp", "rid", f"http://u:s3cret@127.0.0.1:9/?x={form}", "3")
    assert not any("s3cret" in line for line in lines)


def test_summary_lines_name_the_folder_run_and_ui_command(tmp_path):
    uri = f"sqlite:///{tmp_path}/my store/mlflow.db"
    lines = tracking.summary_lines("event run finished", ["test accuracy 50.0%"], tmp_path, "abc123", uri, "4")
    text = "\n".join(lines)
    assert lines[0] == "event run finished" and "test accuracy 50.0%" in text
    assert f"outputs:    {tmp_path.resolve()}" in text and "abc123" in text
    assert f"mlflow ui --backend-store-uri '{uri}'" in text  # quoted: the path has a space
    assert "http://127.0.0.1:5000/#/experiments/4/runs/abc123?workflowType=machine_learning" in text
    assert "http://127.0.0.1:5000/#/experiments/4/runs?viewStateShareKey=snnstudy&workflowType=machine_learning" in text
    server = tracking.summary_lines("t", [], None, "r", "http://127.0.0.1:5005", "2")
    assert any("http://127.0.0.1:5005/#/experiments/2/runs/r?workflowType=machine_learning" in line for line in server)
    assert not any("outputs:" in line for line in server)


def test_experiments_are_model_training_ones(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = tracking.client(uri)
    new = tracking.experiment_id(c, "fresh", str(tmp_path / "mlruns"))
    assert c.get_experiment(new).tags[records.EXPERIMENT_KIND_TAG] == records.EXPERIMENT_KIND_TRAINING
    old = c.create_experiment("older")  # made before the tag existed
    assert records.EXPERIMENT_KIND_TAG not in c.get_experiment(old).tags
    assert tracking.experiment_id(c, "older", None) == old
    assert c.get_experiment(old).tags[records.EXPERIMENT_KIND_TAG] == records.EXPERIMENT_KIND_TRAINING


def test_a_stop_while_a_run_is_created_ends_that_run(tmp_path, monkeypatch):
    cfg = {"uri": f"sqlite:///{tmp_path}/mlflow.db", "experiment": "e"}

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(tracking.runs, "log_params", interrupted)  # where Run looks it up
    with pytest.raises(KeyboardInterrupt):
        tracking.Run(cfg, {}, {"a": "1"})
    c = tracking.client(cfg["uri"])
    (run,) = c.search_runs([c.get_experiment_by_name("e").experiment_id])
    assert run.info.status == "KILLED" and run.data.tags[records.STATE_TAG] == "failed"
    assert run.data.tags[records.PROCESS_TAG] == tracking.process_label()


def test_runs_abandoned_by_stopped_processes_are_ended(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = tracking.client(uri)
    exp = tracking.experiment_id(c, "e", None)
    parent = c.create_run(exp).info.run_id
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    labels = {"dead": tracking.process_label(int(dead)), "stopped": tracking.process_label(),
              "alive": tracking.process_label(os.getppid()), "remote": "elsewhere:1"}
    runs = {k: c.create_run(exp, tags={records.PARENT_TAG: parent, records.PROCESS_TAG: v}).info.run_id
            for k, v in labels.items()}
    other = c.create_run(exp, tags={records.PROCESS_TAG: labels["dead"]}).info.run_id  # another parent's
    ended = tracking.end_abandoned_runs(c, parent, {labels["stopped"]}, "why")
    assert sorted(ended) == sorted([runs["dead"], runs["stopped"]])
    for k, run_id in runs.items():
        info = c.get_run(run_id)
        assert info.info.status == ("KILLED" if k in ("dead", "stopped") else "RUNNING")
        assert (info.data.tags.get(records.ERROR_TAG) == "why") == (k in ("dead", "stopped"))
    assert c.get_run(other).info.status == "RUNNING" and c.get_run(parent).info.status == "RUNNING"


def test_file_lock_excludes_another_process(tmp_path):
    lock = tmp_path / "x.lock"
    child = ("import sys, fcntl; f = open(sys.argv[1], 'a+')\n"
             "try:\n    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB); print('free')\n"
             "except BlockingIOError:\n    print('held')\n")
    with tracking.file_lock(lock):
        held = subprocess.run([sys.executable, "-c", child, str(lock)], capture_output=True, text=True, timeout=60)
    free = subprocess.run([sys.executable, "-c", child, str(lock)], capture_output=True, text=True, timeout=60)
    assert held.stdout.strip() == "held" and free.stdout.strip() == "free"
    assert tracking.lock_path(f"sqlite:///{tmp_path}/mlflow.db") == tmp_path / "mlflow.db.lock"
    other = tracking.lock_path("postgresql://u:s3cret@h/db")
    assert "s3cret" not in str(other) and other == tracking.lock_path("postgresql://u:s3cret@h/db")


_STARTER = """
import sys, time
from pathlib import Path
go, uri, root = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
from snnstudy import tracking
while not go.exists():
    time.sleep(0.005)
c = tracking.client(uri)
exp = tracking.experiment_id(c, "together", root)
run = c.create_run(exp)
c.set_terminated(run.info.run_id)
print(exp)
"""


def test_processes_started_together_on_a_fresh_store_all_succeed(tmp_path):
    """Three processes wait on one signal, then open the same new sqlite store at once (without
    the lock, schema creation races: 'table ... already exists', alembic's one-row check)."""
    go, uri = tmp_path / "go", f"sqlite:///{tmp_path}/mlflow.db"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-c", _STARTER, str(go), uri, str(tmp_path / "mlruns")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(3)]
    time.sleep(8)  # let all three import mlflow and reach the wait (correctness does not depend on it)
    go.touch()
    results = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err[-3000:]
    assert len({out.strip() for out, _ in results}) == 1
    c = MlflowClient(uri)
    exp = c.get_experiment_by_name("together")
    assert len(c.search_runs([exp.experiment_id])) == 3


def test_an_unreachable_store_is_one_redacted_error(tmp_path, monkeypatch):
    monkeypatch.setattr("mlflow.store.db.utils.MAX_RETRY_COUNT", 1)  # MLflow retries for ~100 s
    (tmp_path / "a_folder").mkdir()  # not a database file
    bad = f"sqlite:///{tmp_path}/a_folder?password=s3cret"
    with pytest.raises(tracking.TrackingError) as err:
        tracking.client(bad)
    assert "tracking.uri=" in str(err.value) and "s3cret" not in str(err.value)
    assert err.value.__cause__ is None and err.value.__suppress_context__


@pytest.fixture
def log_filter():
    factory = logging.getLogRecordFactory()
    yield redact.install_log_filter
    logging.setLogRecordFactory(factory)
    redact._installed_factory = None
    for h in logging.getLogger().handlers:
        h.removeFilter(redact._FILTER)


@pytest.mark.parametrize("form", PASSWORD_FORMS)
def test_log_filter_masks_every_record(tmp_path, form, log_filter):
    log_filter()
    log_filter()  # twice is harmless
    path = tmp_path / "__main__.log"
    handler = logging.FileHandler(path)  # added after installing, as Hydra's would be
    logger = logging.getLogger("snnstudy.test_redaction")
    logger.addHandler(handler)
    try:
        logger.warning("storage %s", form)
        logger.warning(f"inline {form}")
        try:
            raise ConnectionError(f"cannot reach {form}")
        except ConnectionError:
            logger.exception("failed")
        # a record rebuilt from another process's dict skips the factory; the handler filter catches it
        logging.getLogger().handlers.append(handler)
        redact.install_log_filter()
        rebuilt = logging.makeLogRecord({"msg": "from a worker: %s", "args": (form,), "levelno": 30,
                                         "levelname": "WARNING", "name": "w"})
        handler.handle(rebuilt)
    finally:
        logger.removeHandler(handler)
        if handler in logging.getLogger().handlers:
            logging.getLogger().handlers.remove(handler)
        handler.close()
    text = path.read_text()
    assert "storage" in text and "inline" in text and "ConnectionError" in text and "from a worker" in text
    assert "s3cret" not in text


def test_progress_lines_when_not_a_terminal():
    out = io.StringIO()
    bar = progress.bar(range(1, 4), desc="epochs", unit="epoch", stream=out)
    assert isinstance(bar, progress.Lines)
    for epoch in bar:
        inner = progress.bar(range(5), desc=f"epoch {epoch}/3", unit="batch", leave=False, stream=out)
        for _ in inner:
            inner.set_postfix(loss="0.5")
        bar.set_postfix(loss=f"{epoch / 10:.4f}")
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 3
    assert lines[0].startswith("epochs: 1/3 epoch, ") and lines[0].endswith("loss=0.1000")
    assert lines[2].startswith("epochs: 3/3 epoch")
    assert ", about " in lines[0] and lines[0].count(" left") == 1 and " left" not in lines[2]
    capped = io.StringIO()
    for _ in progress.bar(range(100), desc="decoding", unit="file", lines=10, stream=capped):
        pass
    counts = [line.split()[1] for line in capped.getvalue().splitlines()]
    assert counts[-1] == "100/100" and len(counts) == 10
    manual = io.StringIO()
    with progress.bar(desc="generating", total=3, unit="rec", stream=manual) as b:
        b.update(2)
        b.update()
    assert manual.getvalue().splitlines()[-1].startswith("generating: 3/3 rec")
    silent = io.StringIO()
    for _ in progress.bar(range(3), desc="x", disable=True, stream=silent):
        pass
    assert silent.getvalue() == ""


def test_progress_lines_time_left_is_the_mean_so_far_times_the_steps_to_come(monkeypatch):
    clock = iter([0.0, 30.0, 60.0, 3600.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    out = io.StringIO()
    b = progress.bar(desc="decoding", total=100, unit="file", stream=out)
    b.update(10)  # 30 s for 10 files: 270 s for the other 90
    b.update(10)  # 60 s for 20: 240 s
    b.update(79)  # 3600 s for 99: 36 s
    assert [line.split("about ")[1] for line in out.getvalue().splitlines()] == ["4 min left", "4 min left",
                                                                                 "36 s left"]
    assert progress._duration(0.2) == "under 1 s" and progress._duration(7200) == "2.0 h"


def test_progress_bar_on_a_terminal():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    bar = progress.bar(range(3), desc="epochs", stream=term)
    assert not isinstance(bar, progress.Lines)
    list(bar)
    assert "\r" in term.getvalue()


def _params():
    return CubaParams(threshold=1.25, current_decay=0.25, voltage_decay=0.03, tau_grad=0.03, scale_grad=3.0)


def test_model_pickle_loads_a_network_and_refuses_anything_else(tmp_path):
    net = trained_scnn(_params())
    buf = io.BytesIO()
    torch.save(net, buf, pickle_module=model_pickle)
    buf.seek(0)
    back = torch.load(buf, pickle_module=model_pickle, weights_only=False)
    x = (torch.rand(1, 2, 16, 16, 12) < 0.2).to(torch.uint8)
    assert torch.equal(back(x), net(x))

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = io.BytesIO()
    torch.save({"net": Evil()}, evil, pickle_module=pickle)
    evil.seek(0)
    with pytest.raises(pickle.UnpicklingError, match="not part of an snnstudy network"):
        torch.load(evil, pickle_module=model_pickle, weights_only=False)
    assert not marker.exists()
    other_class = io.BytesIO()
    torch.save({"c": __import__("collections").Counter("ab")}, other_class, pickle_module=pickle)
    other_class.seek(0)
    with pytest.raises(pickle.UnpicklingError, match="collections.Counter"):
        torch.load(other_class, pickle_module=model_pickle, weights_only=False)


def test_example_window_keeps_the_active_steps():
    x = torch.zeros(2, 4, 4, 30, dtype=torch.uint8)
    x[0, 1, 1, 12] = 1
    y = torch.zeros(1, 3, 3, 30, dtype=torch.uint8)
    y[0, 0, 0, 14] = 2
    wx, wy = tracking.example_window([x, y], steps=8)
    assert wx.shape == (2, 4, 4, 8) and wy.shape == (1, 3, 3, 8)
    assert int(wx[0, 1, 1, 0]) == 1 and int(wy[0, 0, 0, 2]) == 2
    late = torch.zeros(1, 2, 2, 10, dtype=torch.uint8)
    late[0, 0, 0, 9] = 1
    (w,) = tracking.example_window([late], steps=8)
    assert w.shape[-1] == 8 and int(w.sum()) == 1  # clipped to the end, still 8 steps


def test_logged_model_registers_and_loads(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = tracking.client(uri)
    exp = tracking.experiment_id(c, "models", str(tmp_path / "mlruns"))
    run = c.create_run(exp)
    net = trained_scnn(_params())
    sample = (torch.rand(2, 16, 16, 20) < 0.2).to(torch.uint8)
    tracking.log_model(c, exp, run.info.run_id, net, [sample])
    c.set_terminated(run.info.run_id)
    info = mlflow.models.get_model_info(f"runs:/{run.info.run_id}/model")
    spec = info.signature.inputs.inputs[0]
    assert spec.type == np.dtype("uint8")
    assert spec.shape == (-1, 2, 16, 16, -1)
    assert info.signature.outputs.inputs[0].shape == (-1, 5, -1)
    version = tracking.register_model(uri, run.info.run_id, "snn-event")
    assert version == "1"
    assert tracking.register_model(uri, run.info.run_id, "snn-event") == "2"
    mv = MlflowClient(uri).get_model_version("snn-event", "1")
    assert mv.run_id == run.info.run_id
    loaded = mlflow.pytorch.load_model("models:/snn-event/1")
    example = mlflow.models.Model.load(f"runs:/{run.info.run_id}/model").load_input_example()
    x = torch.from_numpy(example)
    assert x.dtype == torch.uint8 and x.shape == (1, 2, 16, 16, tracking.EXAMPLE_STEPS)
    assert torch.equal(loaded(x), net(x))
    bare = c.create_run(exp)
    with pytest.raises(ValueError, match="has no MLflow model"):
        tracking.register_model(uri, bare.info.run_id, "snn-event")
    with pytest.raises(ValueError, match="no run"):
        tracking.register_model(uri, "0" * 32, "snn-event")


def test_the_logged_model_loads_in_a_fresh_process(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = tracking.client(uri)
    exp = tracking.experiment_id(c, "fresh-process", str(tmp_path / "mlruns"))
    run = c.create_run(exp)
    net = trained_scnn(_params())
    tracking.log_model(c, exp, run.info.run_id, net, [(torch.rand(2, 16, 16, 20) < 0.3).to(torch.uint8)])
    code = ("import sys, mlflow, torch\n"
            "mlflow.set_tracking_uri(sys.argv[1]); uri = f'runs:/{sys.argv[2]}/model'\n"
            "m = mlflow.pytorch.load_model(uri)\n"
            "x = torch.from_numpy(mlflow.models.Model.load(uri).load_input_example())\n"
            "torch.save([m(x), m(torch.load(sys.argv[3], weights_only=True))], sys.argv[4])\n")
    whole = (torch.rand(3, 2, 16, 16, 40) < 0.3).to(torch.uint8)
    torch.save(whole, tmp_path / "in.pt")
    out = tmp_path / "out.pt"
    res = subprocess.run([sys.executable, "-c", code, uri, run.info.run_id, str(tmp_path / "in.pt"), str(out)],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 0, res.stderr[-3000:]
    example = torch.from_numpy(mlflow.models.Model.load(f"runs:/{run.info.run_id}/model").load_input_example())
    on_example, on_whole = torch.load(out, weights_only=True)
    assert torch.equal(on_example, net(example))
    expected = net(whole)
    assert bool(expected.any()) and torch.equal(on_whole, expected)


def test_a_report_of_an_unknown_name_lists_the_studies_the_store_has(tmp_path):
    from snnstudy.report import write_report

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    c = MlflowClient(uri)
    exp = c.create_experiment("studies")
    c.create_run(exp, tags={records.KIND_TAG: "study", records.STUDY_TAG: "depth_encoding-smoke"})
    c.create_run(exp, tags={records.KIND_TAG: "trial", records.STUDY_TAG: "a-trial-only"})
    with pytest.raises(SystemExit, match=r"no study or pipeline named 'depth_encoding' .*"
                                         r"its studies and pipelines: depth_encoding-smoke;"):
        write_report("depth_encoding", uri, tmp_path / "out")
