"""End to end: one arm trained and recorded in MLflow; event -> depth -> fusion chaining."""

import math

import pytest
import torch
from conftest import TINY_DATA
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from mlflow.tracking import MlflowClient

from snnstudy import CONF_DIR
from snnstudy.__main__ import error_line
from snnstudy.errors import ConfigError
from snnstudy.job import run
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


def test_run_is_recorded_with_metrics_params_and_artifacts(store, event_and_depth):
    ev, _ = event_and_depth
    c = MlflowClient(f"sqlite:///{store['root']}/mlflow.db")
    r = c.get_run(ev["run_id"])
    assert r.info.status == "FINISHED"
    assert r.data.tags["snnstudy.arm"] == "event"
    assert r.data.params["train.epochs"] == "2" and r.data.params["neuron.threshold"] == "1.25"
    assert r.data.params["arm.name"] == "event"
    for key in ("train/loss", "train/accuracy", "test/loss", "test/accuracy"):
        assert [m.step for m in c.get_metric_history(r.info.run_id, key)] == [1, 2]
    lat = r.data.metrics
    assert lat["latency/sample_ms"] > 0 and lat["latency/p95_sample_ms"] >= lat["latency/sample_ms"] * 0.5
    assert math.isclose(lat["latency/realtime_factor"], 300.0 / lat["latency/sample_ms"], rel_tol=1e-6)
    names = {a.path for a in c.list_artifacts(r.info.run_id)}
    assert {"config.yaml", "confusion_matrix.png", "accuracy.png", "model.pt", "model.net", "classes.txt",
            "latency_ms.txt"} <= names
    assert c.get_experiment(r.info.experiment_id).artifact_location.startswith("file://")


def test_same_seed_same_numbers(store, event_and_depth):
    ev, _ = event_and_depth
    again = _run(store, "event-again", "arm=event", "train.epochs=2")
    assert again["history"] == ev["history"]
    other = _run(store, "event-seed1", "arm=event", "train.epochs=2", "train.seed=1")
    assert other["history"] != ev["history"]


def test_fusion_starts_from_the_arm_runs(store, event_and_depth):
    ev, dp = event_and_depth
    fused = _run(store, "fusion", "arm=fusion", f"arm.init.event={ev['run_id']}",
                 f"arm.init.depth={dp['run_id']}", "arm.freeze_extractors=true")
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
    with pytest.raises(ValueError, match="arm.init.depth is null.*scratch"):
        _run(store, "fusion-half", "arm=fusion", "arm.init.depth=null")
    scratch = _run(store, "fusion-scratch", "arm=fusion", "arm.init.source=scratch", "arm.init.depth=null")
    tags = MlflowClient(f"sqlite:///{store['root']}/mlflow.db").get_run(scratch["run_id"]).data.tags
    assert not any(k.startswith("snnstudy.init.") for k in tags)
    with pytest.raises(ConfigCompositionException) as info:  # the schema's choices, at compose time
        _run(store, "fusion-typo", "arm=fusion", "arm.init.source=both")
    assert error_line(info.value).startswith("arm.init.source: Invalid value 'both'")
    with pytest.raises(ValueError, match="depth.*not 'event'|not 'depth'"):
        _run(store, "fusion-swap", "arm=fusion", f"arm.init.event={dp['run_id']}", f"arm.init.depth={ev['run_id']}")


def test_a_failing_run_is_recorded_as_failed(store, monkeypatch):
    def rmsprop(params, cfg):  # a registered optimizer (the config is valid) that fails in training
        raise ValueError("rmsprop: the optimizer failed")

    monkeypatch.setitem(OPTIMIZERS._items, "rmsprop", rmsprop)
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
