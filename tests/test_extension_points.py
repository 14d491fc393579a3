"""Extension points: a neuron model or an encoder is one class plus one yaml (here both live in
the tests: tests/toy_plugins.py and tests/conf, put on Hydra's search path; nothing under snnstudy/
or conf/ changes); plugins load from outside the package by ``module:`` or ``module:name``;
optimizers, schedules and the loss are built by one factory each."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset
from toy_plugins import (  # a user's own module: importing registers them
    LeakyIntegrateAndFire,
    RateEventEncoder,
)

from snnstudy import arms
from snnstudy.compose import compose
from snnstudy.encoding import DepthEncoder, EventEncoder, make_encoder
from snnstudy.errors import ConfigError
from snnstudy.model import CubaLIF, CubaParams
from snnstudy.model.blocks import Neuron
from snnstudy.model.neuron_models import NEURONS, neuron_params
from snnstudy.train import OPTIMIZERS, SCHEDULES, fit, make_loss, make_optimizer, make_schedule
from snnstudy.validate import validate

TEST_CONF = Path(__file__).parent / "conf"


def _compose(*overrides):
    return compose([f"hydra.searchpath=[file://{TEST_CONF}]", *overrides])


TINY_TOPOLOGY = ["topology.input_pool=1", "topology.conv1.channels=4", "topology.conv1.kernel=3",
                 "topology.pool1=2", "topology.conv2.channels=4", "topology.conv2.kernel=3", "topology.pool2=1",
                 "topology.dense=16", "encoding.event.size=[8,8]"]


# --- neurons -------------------------------------------------------------------------------------


def test_cuba_is_the_registered_default_and_builds_the_same_params():
    cfg = _compose()
    params = neuron_params(cfg.neuron)
    assert params == CubaParams(threshold=1.25, current_decay=1.0, voltage_decay=0.3, tau_grad=0.03,
                                scale_grad=3.0, mode="float")
    layer = params.layer(3, norm=True)
    assert isinstance(layer, CubaLIF) and isinstance(layer, Neuron) and layer.mode == "float"
    assert "cuba" in NEURONS and "toy_if" in NEURONS


def test_unknown_neuron_model_lists_the_registered_ones():
    with pytest.raises(ConfigError, match=r"neuron.name='hodgkin'.*cuba.*toy_if"):
        validate(_compose("neuron.name=hodgkin"))


def test_a_second_neuron_model_trains_a_network():
    """neuron=toy_if (tests/conf/neuron/toy_if.yaml + the class above) builds every block with
    that model and trains: the two classes (ON vs OFF events) are learnt."""
    cfg = _compose("neuron=toy_if", *TINY_TOPOLOGY, "train.lr=0.01", "train.epochs=12", "train.batch_size=8")
    validate(cfg)
    torch.manual_seed(0)
    model = arms.build_model(cfg, [(2, 8, 8)], n_classes=2)
    neurons = [m.neuron for m in model.modules() if hasattr(m, "neuron")]
    assert neurons and all(isinstance(n, LeakyIntegrateAndFire) for n in neurons)

    gen = torch.Generator().manual_seed(0)
    y = torch.arange(32) % 2
    x = torch.zeros(32, 2, 8, 8, 10)
    x[torch.arange(32), y] = (torch.rand(32, 8, 8, 10, generator=gen) < 0.3).float()  # class = polarity
    loader = DataLoader(TensorDataset(x, y), batch_size=8, shuffle=True, generator=gen)
    first = model.features.conv1.weight.detach().clone()
    history = fit(model, loader, loader, cfg.train, torch.device("cpu"), progress=False)
    assert history[-1]["train/loss"] < 0.5 * history[0]["train/loss"], history
    assert history[-1]["test/accuracy"] >= 0.9, history  # chance: 0.5
    assert not torch.equal(first, model.features.conv1.weight)  # the surrogate reaches the first layer


def test_stepped_neuron_rejects_what_it_cannot_do():
    with pytest.raises(ConfigError, match="neuron.norm"):
        neuron_params(_compose("neuron=toy_if").neuron).layer(4, norm=True)
    with pytest.raises(ConfigError, match="neuron.mode"):
        neuron_params(_compose("neuron=toy_if", "neuron.mode=exact").neuron)
    layer = neuron_params(_compose("neuron=toy_if").neuron).layer(4)
    z = torch.rand(2, 4, 5)
    assert not layer.fusable(z, 2)
    out = layer(z, delay=True)
    assert torch.equal(out[..., 0], torch.zeros(2, 4)) and torch.equal(out[..., 1:], layer(z)[..., :-1])


# --- encoders ------------------------------------------------------------------------------------


def test_encoders_are_picked_by_name():
    cfg = _compose()
    assert isinstance(make_encoder(cfg.encoding, "event"), EventEncoder)
    assert isinstance(make_encoder(cfg.encoding, "depth"), DepthEncoder)
    event, depth = arms.encoders(cfg.encoding, "fusion")
    assert event.size == (128, 128) and depth.size == (160, 120)
    assert depth.options["transform"] == "linear" and type(depth.options["transform"]) is str


def test_a_second_encoder_feeds_an_arm():
    from snnstudy.data.types import EVENT_DTYPE

    cfg = _compose("encoding/event=toy_rate", *TINY_TOPOLOGY, "encoding.dt_ms=10", "encoding.sample_ms=50")
    validate(cfg)
    (enc,) = arms.encoders(cfg.encoding, "event")
    assert isinstance(enc, RateEventEncoder)
    ev = np.zeros(3, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = [0, 127, 127], [0, 127, 127], [1, 0, 0]
    rec = type("Rec", (), {"events": ev, "event_size": (128, 128)})()
    out = enc(rec)
    assert out.shape == (2, 8, 8, 5) and out[1, 0, 0, 0] == 1 and out[0, 7, 7, 4] == 2


def test_unknown_encoder_lists_the_registered_ones():
    with pytest.raises(ConfigError, match=r"encoding.depth.name='rate'.*ttfs"):
        validate(_compose("encoding.depth.name=rate"))


# --- optimizers, schedules, loss --------------------------------------------------------------------


@pytest.mark.parametrize("name", OPTIMIZERS.names())
def test_every_optimizer_is_built_from_config(name):
    w = torch.nn.Parameter(torch.ones(3))
    opt = make_optimizer([w], {"optimizer": name, "lr": 0.1, "weight_decay": 0.0})
    assert opt.param_groups[0]["lr"] == 0.1
    w.sum().backward()
    opt.step()
    assert bool((w < 1).all())


def test_schedules_and_loss_come_from_config():
    assert {"adam", "adamw", "sgd"} <= set(OPTIMIZERS.names()) and set(SCHEDULES.names()) == {"cosine", "none"}
    opt = make_optimizer([torch.nn.Parameter(torch.ones(1))], {"optimizer": "sgd", "lr": 1.0})
    assert make_schedule(opt, "none", 5) is None and make_schedule(opt, None, 5) is None
    sched = make_schedule(opt, "cosine", 4)
    for _ in range(4):
        opt.step()
        sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ConfigError, match="train.schedule='step'"):
        make_schedule(opt, "step", 5)
    with pytest.raises(ConfigError, match="train.optimizer='rmsprop'"):
        make_optimizer([], {"optimizer": "rmsprop", "lr": 1.0})
    loss = make_loss(_compose("train.loss.true_rate=0.5", "train.loss.false_rate=0.1").train)
    assert (loss.true_rate, loss.false_rate) == (0.5, 0.1)


def test_a_job_runs_with_the_second_neuron_model(tmp_path):
    """The whole job (data, training, records, model logging) with neuron=toy_if; the Lava and
    NIR exports, which are CUBA's, are left out for it."""
    from conftest import TINY_DATA
    from mlflow.tracking import MlflowClient

    from snnstudy.job import run

    cfg = _compose(*TINY_DATA, "neuron=toy_if", f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
                   f"tracking.artifact_root={tmp_path}/mlruns", "tracking.experiment=toy",
                   f"cache_dir={tmp_path.parent}/toy-cache")
    result = run(cfg, output_dir=tmp_path / "out", progress=False)
    assert 0.0 <= result["test/accuracy"] <= 1.0
    run_ = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(result["run_id"])
    assert run_.info.status == "FINISHED" and run_.data.params["neuron.name"] == "toy_if"
    assert not (tmp_path / "out" / "model.net").exists()


# --- one mechanism: typed plugin configs, and plugins loaded from outside the package ---------------


def test_a_plugins_typed_config_checks_its_keys_types_and_ranges():
    params = neuron_params(_compose("neuron=toy_if", "neuron.decay=0.5").neuron)
    assert params.options["decay"] == 0.5 and params.options["threshold"] == 1.0
    for override, key in [("neuron.decay=1.5", "neuron.decay"), ("neuron.decay=fast", "neuron.decay"),
                          ("+neuron.leak=1", "neuron.leak"), ("neuron.dropout=1", "neuron.dropout")]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            validate(_compose("neuron=toy_if", override))
    with pytest.raises(ConfigError, match=r"neuron\.voltage_decay.*\[0, 1\]"):  # the built-in one, the same way
        neuron_params(_compose("neuron.voltage_decay=2").neuron)


def test_every_registry_loads_a_plugin_by_module():
    from snnstudy.study import make_sampler, parse_space

    w = torch.nn.Parameter(torch.ones(2))
    opt = make_optimizer([w], {"optimizer": "toy_plugins:sign_sgd", "lr": 0.5})
    assert type(opt) is torch.optim.SGD and opt.param_groups[0]["momentum"] == 0.0
    space = parse_space({"train.lr": "interval(0.001, 0.1)"})
    sampler = make_sampler({"sampler": "toy_plugins:toy_random", "seed": 3}, space, worker=0)
    assert type(sampler).__name__ == "RandomSampler"
    with pytest.raises(ConfigError, match=r"train\.optimizer='no_such_pkg\.mod'.*cannot import"):
        make_optimizer([w], {"optimizer": "no_such_pkg.mod:lion", "lr": 0.5})
    with pytest.raises(ConfigError, match=r"neuron\.module='no_such_pkg'.*cannot import"):
        validate(_compose("neuron=toy_if", "neuron.module=no_such_pkg"))
    with pytest.raises(ConfigError, match=r"encoding\.event\.name='toy_rate_2'"):
        validate(_compose("encoding/event=toy_rate", "encoding.event.name=toy_rate_2", *TINY_TOPOLOGY))


def test_the_command_line_runs_plugins_from_a_users_module(tmp_path):
    """``python -m snnstudy --config-dir`` runs a study whose neuron, event encoder, optimizer and
    sampler only a module outside the package defines (on PYTHONPATH, named by ``module:`` and
    ``module:name``): its workers load them too, and every trial trains with them."""
    import os
    import subprocess
    import sys

    import optuna
    from conftest import TINY_DATA
    from mlflow.tracking import MlflowClient

    here = Path(__file__).parent
    env = {**os.environ, "PYTHONPATH": str(here)}
    cmd = [sys.executable, "-m", "snnstudy", "--config-dir", str(TEST_CONF), "+sweep=event_encoding", *TINY_DATA,
           "neuron=toy_if", "encoding/event=toy_rate", *TINY_TOPOLOGY, "train.optimizer=toy_plugins:sign_sgd",
           "train.epochs=1", "~sweep.params", "+sweep.params={train.lr: 'choice(0.01, 0.02)'}",
           "sweep.sampler=toy_plugins:toy_random", "sweep.n_trials=2", "sweep.n_workers=1", "sweep.pruner=none",
           "sweep.cv_folds=null", "sweep.confirm_seeds=0", "sweep.study_name=plugins",
           f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"tracking.artifact_root={tmp_path}/mlruns",
           "tracking.experiment=plugins", f"cache_dir={tmp_path}/cache"]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    study = optuna.load_study(study_name="plugins", storage=f"sqlite:///{tmp_path}/optuna.db")
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"]
    c = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    runs = c.search_runs([c.get_experiment_by_name("plugins").experiment_id], "tags.`snnstudy.kind` = 'trial'")
    assert len(runs) == 2
    for run in runs:
        p = run.data.params
        assert (p["neuron.name"], p["encoding.event.name"], p["train.optimizer"], p["sweep.sampler"]) == \
            ("toy_if", "toy_rate", "toy_plugins:sign_sgd", "toy_plugins:toy_random")
    bad = subprocess.run([*cmd, "neuron.module=toy_plugins_missing", "sweep.study_name=plugins2"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "neuron.module" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_exporters_declare_what_they_can_hold():
    """Each format says why it cannot hold a network: netx takes one input of CUBA neurons, NIR
    every CUBA arm (the fusion network as one graph), the MLflow model anything."""
    from snnstudy.exporters import EXPORTERS

    def held(model):
        return {n for n in EXPORTERS if EXPORTERS.get(n)().unsupported(model) is None}

    shape = (2, 8, 8, 5)
    cuba = arms.build_model(_compose(*TINY_TOPOLOGY), [shape], 2)
    fusion = arms.build_model(_compose("arm=fusion", *TINY_TOPOLOGY), [shape, shape], 2)
    toy = arms.build_model(_compose("neuron=toy_if", *TINY_TOPOLOGY), [shape], 2)
    assert (held(cuba), held(fusion), held(toy)) == ({"mlflow", "netx", "nir"}, {"mlflow", "nir"}, {"mlflow"})
    assert "fusion" in EXPORTERS.get("netx")().unsupported(fusion)
