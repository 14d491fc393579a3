"""Plugins defined outside the package, as a user's own module would be: a neuron model with a typed
config, an event encoder, an optimizer and a sampler. Loaded by ``neuron.module: toy_plugins``
(tests/conf), by a ``toy_plugins:NAME`` name, or by importing this module."""

from dataclasses import dataclass

import numpy as np
import optuna
import torch

from snnstudy.encoding import ENCODERS
from snnstudy.errors import ConfigError
from snnstudy.model.neuron_models import NEURONS, NeuronConfig, SteppedNeuron
from snnstudy.study import SAMPLERS
from snnstudy.train import OPTIMIZERS


@dataclass
class ToyIFConfig(NeuronConfig):
    threshold: float = 1.0
    decay: float = 0.8  # fraction of the voltage kept per step

    def __post_init__(self):
        super().__post_init__()
        if not 0 <= self.decay <= 1:
            raise ConfigError("neuron.decay", self.decay, "must be in [0, 1]")


@NEURONS.register("toy_if", config=ToyIFConfig)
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

    deterministic = True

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


@OPTIMIZERS.register("sign_sgd")
def sign_sgd(params, cfg):
    """Plain SGD (no momentum): a different optimizer than the built-in three."""
    return torch.optim.SGD(params, lr=float(cfg["lr"]), momentum=0.0)


@SAMPLERS.register("toy_random")
def toy_random(space, seed):
    return optuna.samplers.RandomSampler(seed=seed)
