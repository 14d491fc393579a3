"""End to end: one arm trained and recorded in MLflow; event -> depth -> fusion chaining."""

import math
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import torch
from conftest import REPO, TINY_DATA, run_cli
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from mlflow.tracking import MlflowClient

from snnstudy import CONF_DIR, records, tracking
from snnstudy.__main__ import error_line
from snnstudy.errors import ConfigError
from snnstudy.job import run
from snnstudy.model.network import FusionSCNN, PackedInputs
from snnstudy.registry import Plugin
from snnstudy.train import OPTIMIZERS, NonFiniteLossError, fit


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("records")
    return {
        "root": root,
        "overrides": TINY_DATA + [
            f"tracking.uri=sqlite:///{root}/mlflow.db",
            f"tracking.artifact_root={root}/mlruns",
            f"cache_dir={root}/cache",
            "tracking.experiment=test",
        ],
    }


def _cfg(store, *extra):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=[*store["overrides"], *extra])


def _run(store, name, *extra):
    return run(_cfg(store, *extra), output_dir=store["root"] / name, progress=False)


@pytest.fixture(scope="module")
def event_and_depth(store):
    return _run(store, "event", "arm=event", "train.epochs=2"), _run(store, "depth", "arm=depth")


@pytest.fixture(scope="module")
def fused(store, event_and_depth):
    ev, dp = event_and_depth
    return _run(store, "fusion", "arm=fusion", f"arm.init.event={ev['run_id']}",
                f"arm.init.depth={dp['run_id']}", "arm.freeze_extractors=true")


def test_run_is_recorded_with_metrics_params_and_artifacts(store, event_and_depth):
    ev, _ = event_and_depth
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    r = c.get_run(ev["run_id"])
    assert r.info.status == "FINISHED"
    assert r.data.tags["snnstudy.arm"] == "event"
    assert r.data.params["train.epochs"] == "2" and r.data.params["neuron.threshold"] == "1.25"
    assert r.data.params["arm.name"] == "event"
    for key in ("train/loss", "train/accuracy", "test/loss"):
        assert [m.step for m in c.get_metric_history(r.info.run_id, key)] == [1, 2]
    # the final accuracy is the last epoch's point once more, linked to the logged model (its page
    # lists it): same step and value, so the curve is unchanged
    points = [(m.step, m.value) for m in c.get_metric_history(r.info.run_id, "test/accuracy")]
    assert [s for s, _ in points] == [1, 2, 2] and points[1] == points[2]
    lat = r.data.metrics
    assert lat["latency/sample_ms"] > 0 and lat["latency/p95_sample_ms"] >= lat["latency/sample_ms"] * 0.5
    assert math.isclose(lat["latency/realtime_factor"], 300.0 / lat["latency/sample_ms"], rel_tol=1e-6)
    names = {a.path for a in c.list_artifacts(r.info.run_id)}
    assert {"config.yaml", "confusion_matrix.png", "accuracy.png", "model.pt", "model.net", "classes.txt",
            "latency_ms.txt"} <= names
    assert c.get_experiment(r.info.experiment_id).artifact_location.startswith("file://")


def test_the_final_model_is_evaluated_once_per_split(store, monkeypatch, tmp_path):
    """The scored split's confusion matrix comes from the last epoch's evaluation, not a second pass."""
    import snnstudy.job
    import snnstudy.train

    calls = []
    real = snnstudy.train.evaluate

    def counting(model, loader, *args):
        calls.append(len(loader.dataset))
        return real(model, loader, *args)

    monkeypatch.setattr(snnstudy.train, "evaluate", counting)
    monkeypatch.setattr(snnstudy.job, "evaluate", counting)
    result = run(_cfg(store, "arm=event", "train.epochs=2", "tracking.log_model=false"),
                 output_dir=tmp_path / "once", progress=False)
    assert len(calls) == 4  # val and test, two epochs
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    path = c.download_artifacts(result["run_id"], "confusion_matrix.csv", str(tmp_path))
    with open(path) as fh:
        cm = [[int(v) for v in line.split(",")] for line in fh.read().splitlines()]
    assert sum(map(sum, cm)) == calls[-1]
    assert math.isclose(sum(cm[i][i] for i in range(len(cm))) / calls[-1], result["test/accuracy"])


def test_latency_of_the_event_engine_and_its_conditions(store, event_and_depth):
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    for result in event_and_depth:
        r = c.get_run(result["run_id"])
        m, tags = r.data.metrics, r.data.tags
        assert m[records.LATENCY_EVENT_MS] > 0 and m[records.LATENCY_EVENT_P95_MS] >= m[records.LATENCY_EVENT_MS]
        assert m[records.LATENCY_P95_MS] >= m[records.LATENCY_SAMPLE_MS]  # medians now, p95 above them
        assert int(tags[records.LATENCY_THREADS_TAG]) == torch.get_num_threads()
        assert len(tags[records.LATENCY_LOAD_TAG].split()) == 3
        assert tags[records.LATENCY_EVENT_BACKEND_TAG] in ("native", "torch")
        assert tags[records.ISA_TAG] in ("baseline", "avx2", "avx512", "none")
        assert m[records.LATENCY_EVENT_SYNOPS] > 0
        assert math.isclose(m[records.LATENCY_EVENT_NS_PER_SYNOP],
                            1e6 * m[records.LATENCY_EVENT_MS] / m[records.LATENCY_EVENT_SYNOPS], rel_tol=1e-6)
        for key in (records.LATENCY_EVENT_MS, records.LATENCY_SAMPLE_MS, records.LATENCY_REALTIME):
            assert [h.step for h in c.get_metric_history(r.info.run_id, key)] == [0]  # once, no fake step
        times = mlflow.artifacts.load_text(f"{r.info.artifact_uri}/{records.LATENCY_EVENT_ARTIFACT}").split()
        assert len(times) == 2  # train.latency_samples
        assert math.isclose(statistics.median(map(float, times)), m[records.LATENCY_EVENT_MS], rel_tol=1e-3)


def test_event_and_depth_runs_log_a_nir_graph(store, event_and_depth, tmp_path):
    import nir

    import snnstudy.nir as snir
    from snnstudy.arms import load_checkpoint

    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    for res in event_and_depth:
        path = c.download_artifacts(res["run_id"], "model.nir", str(tmp_path / res["run_id"]))
        graph = nir.read(path)
        kinds = {type(n).__name__ for n in graph.nodes.values()}
        assert {"CubaLIF", "Conv2d", "Affine", "Flatten", "Delay"} <= kinds
        ckpt = load_checkpoint(res["checkpoint"])
        assert list(graph.nodes["output"].output_type["output"]) == [len(ckpt["classes"])]
        back = snir.load(path).state_dict()  # the trained weights and norm means (float mode)
        assert back.keys() <= ckpt["state_dict"].keys()
        for key, value in back.items():
            assert torch.equal(value, ckpt["state_dict"][key]), key


def test_same_seed_same_numbers(store, event_and_depth):
    ev, _ = event_and_depth
    again = _run(store, "event-again", "arm=event", "train.epochs=2")
    assert again["history"] == ev["history"]
    other = _run(store, "event-seed1", "arm=event", "train.epochs=2", "train.seed=1")
    assert other["history"] != ev["history"]


def test_run_names_and_experiment_kind(store, event_and_depth, fused):
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    ev, dp = (c.get_run(r["run_id"]) for r in event_and_depth)
    assert ev.info.run_name == "event · synthetic" and dp.info.run_name == "depth · synthetic"
    assert c.get_run(fused["run_id"]).info.run_name == "fusion · synthetic"
    exp = c.get_experiment(ev.info.experiment_id)
    assert exp.tags[records.EXPERIMENT_KIND_TAG] == records.EXPERIMENT_KIND_TRAINING


def test_a_run_ends_with_its_summary(store, capsys):
    result = _run(store, "summary", "arm=event", "tracking.run_name='my event try'")
    out = capsys.readouterr().out
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    assert c.get_run(result["run_id"]).info.run_name == "my event try"
    assert "event run 'my event try' finished" in out and "test accuracy" in out
    assert "event engine (" in out and "dense float" in out and "M synops" in out
    assert re.search(r"threads, kernels (baseline|avx2|avx512|none), load average", out), out
    assert str((store["root"] / "summary").resolve()) in out and result["run_id"] in out
    assert f"mlflow ui --backend-store-uri sqlite:///{store['root']}/mlflow.db" in out


def test_every_arm_logs_an_mlflow_model_that_loads_in_a_fresh_process(store, event_and_depth, fused, tmp_path):
    """load_model("runs:/<id>/model") in a new interpreter, run on the logged input example and
    on whole samples, gives the spikes of the network rebuilt from the run's model.pt."""
    from snnstudy import arms

    uri = f"sqlite:///{store['root']}/mlflow.db"
    code = ("import sys, mlflow, torch\n"
            "mlflow.set_tracking_uri(sys.argv[1])\n"
            "for run_id, inp, out in zip(sys.argv[2::3], sys.argv[3::3], sys.argv[4::3]):\n"
            "    uri = f'runs:/{run_id}/model'\n"
            "    net = mlflow.pytorch.load_model(uri)\n"
            "    ex = torch.from_numpy(mlflow.models.Model.load(uri).load_input_example())\n"
            "    whole = torch.load(inp, weights_only=True)\n"
            "    served = torch.from_numpy(mlflow.pyfunc.load_model(uri).predict(whole.numpy()))\n"
            "    torch.save([net(ex), net(whole), served], out)\n")
    results = [*event_and_depth, fused]
    nets, args = [], []
    for i, (result, arm) in enumerate(zip(results, ("event", "depth", "fusion"), strict=True)):
        ckpt = arms.load_checkpoint(result["checkpoint"])
        shapes = [tuple(s) for s in ckpt["input_shapes"]]
        net = arms.build_model(_cfg(store, f"arm={arm}"), shapes, len(ckpt["classes"]))
        net.load_state_dict(ckpt["state_dict"])
        nets.append(net.eval())
        torch.manual_seed(i)
        whole = [(torch.rand(2, *s) < 0.3).to(torch.uint8) for s in shapes]  # two samples, all T steps
        whole = PackedInputs.pack(*whole) if arm == "fusion" else whole[0]  # fusion: one array (pyfunc)
        torch.save(whole, tmp_path / f"in{i}.pt")
        args += [result["run_id"], str(tmp_path / f"in{i}.pt"), str(tmp_path / f"out{i}.pt")]
    res = subprocess.run([sys.executable, "-c", code, uri, *args], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert res.returncode == 0, res.stderr[-3000:]
    mlflow.set_tracking_uri(uri)
    for i, (result, net) in enumerate(zip(results, nets, strict=True)):
        n_classes = len(arms.load_checkpoint(result["checkpoint"])["classes"])
        info = mlflow.models.get_model_info(f"runs:/{result['run_id']}/model")
        ex = mlflow.models.Model.load(f"runs:/{result['run_id']}/model").load_input_example()
        whole = torch.load(tmp_path / f"in{i}.pt", weights_only=True)
        (spec,) = info.signature.inputs.inputs
        assert spec.shape == (-1, *whole.shape[1:-1], -1) and str(spec.type) == "uint8"
        if isinstance(net, FusionSCNN):
            expected = [PackedInputs(net)(torch.from_numpy(ex)), PackedInputs(net)(whole)]
        else:
            expected = [net(torch.from_numpy(ex)), net(whole)]
        assert info.signature.outputs.inputs[0].shape == (-1, n_classes, -1)
        got = torch.load(tmp_path / f"out{i}.pt", weights_only=True)
        assert got[0].shape[-1] == tracking.EXAMPLE_STEPS and bool(expected[1].any())  # the check can fail
        assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1]), result["run_id"]
        assert torch.equal(got[2], expected[1])  # mlflow.pyfunc's predict, the fusion network's too


def test_the_safe_loader_rebuilds_a_run_and_never_runs_code_from_its_artifacts(store, event_and_depth, tmp_path):
    """arms.load_model reads config.yaml (plain YAML) and model.pt (weights_only): the network it
    gives equals the trained one, and a model.pt swapped for a pickle that calls os.system is
    refused with nothing run."""
    import pickle

    from snnstudy import arms

    uri = f"sqlite:///{store['root']}/mlflow.db"
    ev, _ = event_and_depth
    net = arms.load_model(f"runs:/{ev['run_id']}", uri)
    ckpt = arms.load_checkpoint(ev["checkpoint"])
    assert net.classes == ckpt["classes"]
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), ckpt["state_dict"].values(), strict=True))

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    c = MlflowClient(uri)
    stored = Path(c.get_run(ev["run_id"]).info.artifact_uri.removeprefix("file://")) / "model.pt"
    original = stored.read_bytes()
    try:
        with open(stored, "wb") as f:
            pickle.dump({"arm": "event", "state_dict": Evil()}, f)
        with pytest.raises(ValueError, match="cannot read checkpoint"):
            arms.load_model(ev["run_id"], uri)
    finally:
        stored.write_bytes(original)
    assert not marker.exists()


def test_fusion_starts_from_the_arm_runs(store, event_and_depth, fused):
    ev, dp = event_and_depth
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    tags = c.get_run(fused["run_id"]).data.tags
    assert tags["snnstudy.arm"] == "fusion"
    assert tags["snnstudy.init.event"] == ev["run_id"] and tags["snnstudy.init.depth"] == dp["run_id"]
    # Frozen extractors: the fused model's event features are the event arm's, bit for bit.
    ev_sd = torch.load(ev["checkpoint"], weights_only=True)["state_dict"]
    fu_sd = torch.load(fused["checkpoint"], weights_only=True)["state_dict"]
    for key, value in ev_sd.items():
        if key.startswith("features."):
            assert torch.equal(fu_sd["event_" + key], value), key


def test_fusion_latest_and_bad_sources(store, event_and_depth):
    ev, dp = event_and_depth
    fused = _run(store, "fusion-latest", "arm=fusion", "arm.init.event=latest", "arm.init.depth=latest")
    tags = MlflowClient(f"sqlite:///{store['root']}/mlflow.db").get_run(fused["run_id"]).data.tags
    assert tags["snnstudy.init.depth"] == dp["run_id"]
    with pytest.raises(ValueError, match="arm.init.event"):
        _run(store, "fusion-bad", "arm=fusion", "arm.init.event=nope", "arm.init.depth=latest")
    with pytest.raises(ConfigError, match=r"arm\.init\.depth=None: name a run id.*scratch"):
        _run(store, "fusion-half", "arm=fusion", "arm.init.depth=null")
    scratch = _run(store, "fusion-scratch", "arm=fusion", "arm.init.source=scratch", "arm.init.depth=null")
    tags = MlflowClient(f"sqlite:///{store['root']}/mlflow.db").get_run(scratch["run_id"]).data.tags
    assert not any(k.startswith("snnstudy.init.") for k in tags)
    with pytest.raises(ConfigCompositionException) as info:  # the schema's choices, at compose time
        _run(store, "fusion-typo", "arm=fusion", "arm.init.source=both")
    assert error_line(info.value).startswith("arm.init.source: Invalid value 'both'")
    with pytest.raises(ConfigError, match=r"arm\.init\.event='depth': names a checkpoint of the depth arm"):
        _run(store, "fusion-swap", "arm=fusion", f"arm.init.event={dp['run_id']}", f"arm.init.depth={ev['run_id']}")


def test_a_failing_run_is_recorded_as_failed(store, monkeypatch):
    def rmsprop(params, cfg):  # a registered optimizer (the config is valid) that fails in training
        raise ValueError("rmsprop: the optimizer failed")

    monkeypatch.setitem(OPTIMIZERS._items, "rmsprop", Plugin("rmsprop", rmsprop, None))
    with pytest.raises(ValueError):
        _run(store, "bad-lr", "arm=event", "train.optimizer=rmsprop")
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    exp = c.get_experiment_by_name("test")
    failed = c.search_runs([exp.experiment_id], "attributes.status = 'FAILED'")
    assert any("rmsprop" in r.data.tags.get("snnstudy.error", "") for r in failed)


def test_a_bad_value_stops_before_any_run(store):
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")

    def n_runs():
        return len(c.search_runs([e.experiment_id for e in c.search_experiments()]))

    before = n_runs()
    for bad in ("train.optimizer=rmsprop", "train.epochs=0", "encoding.dt_ms=0", "neuron.threshold=0"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            _run(store, "bad-value", "arm=event", bad)
    assert n_runs() == before
    assert not (store["root"] / "bad-value").exists()


def test_nan_loss_stops_with_a_clear_error():
    class Broken(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))

        def forward(self, x):
            return x * self.w * float("nan")

    data = [(torch.ones(3, 5), torch.tensor(0))] * 2
    loader = torch.utils.data.DataLoader(data, batch_size=2)
    cfg = {"optimizer": "adam", "lr": 0.1, "epochs": 1, "loss": {"true_rate": 0.2, "false_rate": 0.03}}
    with pytest.raises(NonFiniteLossError, match="epoch 1, batch 0"):
        fit(Broken(), loader, loader, cfg, torch.device("cpu"), progress=False)


PASSWORD_FORMS = [
    "postgresql+psycopg2://u:s3cret@127.0.0.1:1/db",
    "postgresql://:s3cret@127.0.0.1/db",
    "postgresql://u@127.0.0.1:9/db?password=s3cret",
    "host=127.0.0.1 password=s3cret dbname=x",
]


def _files_with(root, secret=b"s3cret"):
    return [p for p in root.rglob("*") if p.is_file() and secret in p.read_bytes()]


def test_no_password_form_reaches_any_record(tmp_path, monkeypatch):
    """Each form in a config value (params, config.yaml in outputs/ and mlruns/), on the command
    line (the snnstudy.command tag), in the run name, and in a failing run's error text."""
    store = {"root": tmp_path, "overrides": [*TINY_DATA, f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
                                             f"tracking.artifact_root={tmp_path}/mlruns",
                                             "cache_dir=" + os.environ.get("SNNSTUDY_CACHE_DIR", str(tmp_path)),
                                             "tracking.experiment=secrets"]}
    forms = [f"+notes.f{i}='{form}'" for i, form in enumerate(PASSWORD_FORMS)]
    monkeypatch.setattr(sys, "argv", ["snnstudy", *forms, "tracking.uri=" + PASSWORD_FORMS[2]])
    ok = _run(store, "ok", "arm=depth", *forms, f"tracking.run_name='{PASSWORD_FORMS[0]}'")

    def fail(epoch, metrics):
        raise ConnectionError("cannot reach " + " or ".join(PASSWORD_FORMS))

    with pytest.raises(ConnectionError, match="s3cret"):  # the caller sees its own text; the records do not
        run(_cfg(store, "arm=depth"), output_dir=tmp_path / "bad", progress=False, on_epoch=fail)
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    r = c.get_run(ok["run_id"])
    assert r.data.params["notes.f0"] == "postgresql+psycopg2://u:***@127.0.0.1:1/db"
    assert r.data.params["notes.f2"] == "postgresql://u@127.0.0.1:9/db?password=***"
    assert "password=***" in r.data.tags[records.COMMAND_TAG]
    failed = c.search_runs([r.info.experiment_id], "attributes.status = 'FAILED'")
    assert failed and failed[0].data.tags[records.ERROR_TAG].count("***") == len(PASSWORD_FORMS)
    assert r.info.run_name == "postgresql+psycopg2://u:***@127.0.0.1:1/db"
    assert (tmp_path / "ok" / "config.yaml").exists() and (tmp_path / "mlflow.db").exists()
    assert _files_with(tmp_path) == []


def test_command_line_run_names_overrides_prints_lines_and_masks_passwords(store, event_and_depth, tmp_path):
    """The whole command: Hydra's overrides in the run name, the summary on stdout, one plain
    line per epoch (stderr is a pipe here), and no password in stdout, stderr or any file."""
    root = store["root"]
    args = ["train.lr=0.02", f"+notes.note='{PASSWORD_FORMS[0]}'", *store["overrides"], "arm=depth",
            "train.epochs=2", f"+notes.libpq='{PASSWORD_FORMS[3]}'"]
    res = run_cli(args, tmp_path, {"PYTHONPATH": str(REPO)})
    assert res.returncode == 0, res.stderr[-3000:]
    both = res.stdout + res.stderr
    assert "s3cret" not in both and "\r" not in both
    assert [line.split(",")[0] for line in both.splitlines() if line.startswith("epochs: ")] == \
        ["epochs: 1/2 epoch", "epochs: 2/2 epoch"]
    assert not any(line.startswith("epoch 1/2") for line in both.splitlines())  # no per-batch lines
    assert f"mlflow ui --backend-store-uri sqlite:///{root}/mlflow.db" in res.stdout
    run_id = next(line.split()[2] for line in res.stdout.splitlines() if "MLflow run:" in line)
    name = MlflowClient(f"sqlite:///{root}/mlflow.db").get_run(run_id).info.run_name
    assert name.startswith("depth · synthetic · train.lr=0.02 notes.note=postgresql+psycopg2://u:***@")
    assert "tracking.uri" not in name and name.endswith("more)") and len(name) <= 120
    logs = list((tmp_path / "outputs").rglob("__main__.log"))
    assert logs and "done: test accuracy" in logs[0].read_text()
    assert _files_with(tmp_path) == [] and _files_with(root / "mlruns") == []
    assert b"s3cret" not in (root / "mlflow.db").read_bytes()


def test_a_checkpoint_knows_its_time_step_for_streaming_and_nir(store, tmp_path):
    """A dt_ms=20 run's checkpoint rebuilds its network on its own, streams at 20 ms a step and
    exports NIR with dt = 0.02 s (the run's own model.nir too); its stream equals one pass."""
    import nir

    from snnstudy import arms

    res = _run(store, "dt20", "arm=event", "train.epochs=1", "encoding.dt_ms=20", "neuron.threshold=0.5")
    ckpt = arms.load_checkpoint(res["checkpoint"])
    assert ckpt["encoding"]["dt_ms"] == 20.0 and ckpt["neuron"]["name"] == "cuba"
    assert ckpt["encoding"]["sensor_sizes"] == [[ckpt["input_shapes"][0][2], ckpt["input_shapes"][0][1]]]
    model = arms.model_from_checkpoint(res["checkpoint"])
    for key, value in model.state_dict().items():
        assert torch.equal(value, ckpt["state_dict"][key]), key
    stream = arms.streaming_from_checkpoint(res["checkpoint"], engine="dense")
    assert stream.dt_ms == 20.0
    shape = ckpt["input_shapes"][0]
    x = (torch.rand(1, *shape[:3], shape[3], generator=torch.Generator().manual_seed(0)) < 0.3).float()
    with torch.no_grad():
        assert torch.equal(stream.run(x, 4), model(x))
    assert stream.latency_report()["realtime_factor"] > 0
    graph = nir.read(arms.nir_from_checkpoint(res["checkpoint"], tmp_path / "m.nir"))
    assert graph.metadata["dt"] == pytest.approx(0.02)
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    logged = nir.read(c.download_artifacts(res["run_id"], "model.nir", str(tmp_path / "logged")))
    assert logged.metadata["dt"] == pytest.approx(0.02)
    old = {k: v for k, v in ckpt.items() if k not in ("encoding", "neuron", "topology")}
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(Exception, match="before checkpoints kept their encoding"):
        arms.model_from_checkpoint(tmp_path / "old.pt")


def _interrupt_when(args, cwd, marker: str):
    """Ctrl-C (SIGINT to the command's process group, as a terminal sends it) once ``marker``
    appears on its stderr; returns (exit status, stderr)."""
    import signal
    import threading

    # as a terminal's foreground job: a shell's background job (CI under nohup ... &) ignores
    # SIGINT, and a child inherits that, so the command's own disposition is set back first
    proc = subprocess.Popen([sys.executable, "-m", "snnstudy", *args], cwd=cwd, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                            env={**os.environ, "SNNSTUDY_CACHE_DIR": str(cwd / "cache")})
    lines: list[str] = []
    seen = threading.Event()

    def read():
        for line in proc.stderr:
            lines.append(line)
            if marker in line:
                seen.set()
        seen.set()  # ended without it: the test's assertion says so

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert seen.wait(300), "".join(lines)[-2000:]
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(120)
    reader.join(30)
    return proc.returncode, "".join(lines)


@pytest.mark.parametrize("phase, marker, extra", [
    ("data build", "generating", ["data.n_subjects=8", "data.trials=6", "data.workers=2"]),
    ("training", "epochs: 3/", ["train.epochs=500"]),
], ids=["data-build", "training"])
def test_ctrl_c_ends_in_one_line_and_a_started_run_is_killed(tmp_path, phase, marker, extra):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    rc, err = _interrupt_when(["+debug=smoke", *TINY_DATA, *extra, f"tracking.uri={uri}"], tmp_path, marker)
    assert marker in err, err[-2000:]
    assert rc == 130 and "Traceback" not in err, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("interrupted: "), err[-2000:]
    if phase == "training":
        runs = MlflowClient(uri).search_runs([e.experiment_id for e in MlflowClient(uri).search_experiments()])
        assert [r.info.status for r in runs] == ["KILLED"]


def test_a_data_root_that_does_not_exist_is_one_line_naming_the_key(tmp_path):
    res = run_cli(["data=utd_mhad", f"data.root={tmp_path}/nope", f"tracking.uri=sqlite:///{tmp_path}/mlflow.db"],
                  tmp_path, {"SNNSTUDY_CACHE_DIR": str(tmp_path / "cache")}, timeout=120)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert res.stderr.strip().splitlines()[-1] == f"error: data.root={tmp_path}/nope does not exist"
