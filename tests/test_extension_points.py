"""Extension points: a neuron model or an encoder is one class plus one yaml (here both live in
the tests: tests/conf is put on Hydra's search path, nothing under snnstudy/ or conf/ changes);
optimizers, schedules and the loss are built by one factory each."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from snnstudy import arms
from snnstudy.compose import compose
from snnstudy.encoding import ENCODERS, DepthEncoder, EventEncoder, make_encoder
from snnstudy.errors import ConfigError
from snnstudy.model import CubaLIF, CubaParams
from snnstudy.model.blocks import Neuron
from snnstudy.model.neuron_models import NEURONS, SteppedNeuron, neuron_params
from snnstudy.train import OPTIMIZERS, SCHEDULES, fit, make_loss, make_optimizer, make_schedule
from snnstudy.validate import validate

TEST_CONF = Path(__file__).parent / "conf"


# --- the one class of each plugin ----------------------------------------------------------------


@NEURONS.register("toy_if")
class LeakyIntegrateAndFire(SteppedNeuron):
    """Leaky integrate-and-fire, reset to 0, a sigmoid surrogate gradient: not CUBA in any way."""

    def reset(self, z0):
        return torch.zeros_like(z0)

    def step(self, v, z):
        v = float(self.options["decay"]) * v + z
        x = v - float(self.options["threshold"])
        soft = torch.sigmoid(4.0 * x)
        s = (x >= 0).to(v.dtype) + soft - soft.detach()  # forward: a spike; backward: sigmoid'
        return s, v * (1.0 - s.detach())


@ENCODERS["event"].register("toy_rate")
class RateEventEncoder:
    """Each pixel's event count over the sample, repeated as a constant input on every step."""

    def __init__(self, size, dt_ms, sample_ms):
        self.size = tuple(int(v) for v in size)
        self.steps = int(round(float(sample_ms) / float(dt_ms)))

    @classmethod
    def from_config(cls, enc):
        return cls(enc["event"]["size"], enc["dt_ms"], enc["sample_ms"])

    def __call__(self, rec):
        w, h = self.size
        counts = np.zeros((2, h, w), np.float32)
        ev = rec.events
        np.add.at(counts, ((ev["p"] > 0).astype(int), ev["y"] * h // rec.event_size[1],
                           ev["x"] * w // rec.event_size[0]), 1.0)
        return np.repeat(counts[..., None], self.steps, axis=-1)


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
    assert set(OPTIMIZERS.names()) == {"adam", "adamw", "sgd"} and set(SCHEDULES.names()) == {"cosine", "none"}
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
