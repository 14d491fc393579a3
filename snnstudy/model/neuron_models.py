"""Neuron models by name: the ``neuron`` config picks one (``neuron.name``) from ``NEURONS``.

Light on purpose (no torch at import): the models' typed configs are the ``neuron`` group's
Hydra schemas, stored when ``snnstudy`` is imported.

A registered model turns its config into params (the blocks' ``NeuronParams``: a ``mode`` and
a ``layer(num_channels, norm)`` that makes one block's ``Neuron``). CUBA LIF is built in; a
second model is one class plus one yaml, e.g.::

    @NEURONS.register("leaky", config=LeakyConfig)   # LeakyConfig(NeuronConfig): threshold, decay
    class Leaky(SteppedNeuron):
        def reset(self, z0):                   # the state before the first step
            return torch.zeros_like(z0)

        def step(self, v, z):                  # one time step: (spikes, next state)
            v = self.options["decay"] * v + z
            s = spike_fn(v - self.options["threshold"])
            return s, v * (1 - s)

    # conf/neuron/leaky.yaml (or in a --config-dir of your own)
    name: leaky
    module: my_pkg.leaky    # when the class is defined outside the package
    threshold: 1.0
    decay: 0.7
    dropout: 0.1
    norm: none
    mode: float
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from snnstudy.errors import ConfigError
from snnstudy.registry import PluginConfig, Registry
from snnstudy.schema import NeuronMode, Norm, Number

if TYPE_CHECKING:
    from .blocks import NeuronParams


class NeuronModel(Protocol):
    """A registered neuron model: makes its params from the ``neuron`` config (its typed config
    when it registered one, else the node)."""

    def from_config(self, cfg: Any) -> NeuronParams: ...


@dataclass
class NeuronConfig(PluginConfig):
    """What every neuron model's config has: the arm reads these for every block."""

    dropout: Number = "???"  # type: ignore[assignment]
    norm: Norm = "???"  # type: ignore[assignment]
    mode: NeuronMode = "???"  # type: ignore[assignment]

    def __post_init__(self):
        if not 0 <= self.dropout < 1:
            raise ConfigError("neuron.dropout", self.dropout, "must be a finite number in [0, 1)")


NEURONS: Registry[NeuronModel] = Registry("neuron model", "neuron.name")


def neuron_config(cfg: Mapping) -> tuple[NeuronModel, Any]:
    """The model ``neuron.name`` names (``cuba`` when unnamed; ``neuron.module`` imported first)
    and its checked config."""
    return NEURONS.options(cfg, "neuron", name=cfg.get("name") or "cuba")


def neuron_params(cfg: Mapping) -> NeuronParams:
    """The params of the model ``neuron.name`` names, from the config: the one place a ``neuron``
    config becomes params."""
    model, options = neuron_config(cfg)
    return model.from_config(options)


def _in(key: str, value: float, low: float, high: float | None = None, low_open: bool = False) -> None:
    ok = value > low if low_open else value >= low
    if not (ok and (high is None or value <= high)):
        bounds = f"> {low:g}" if high is None and low_open else f"in [{low:g}, {high:g}]"
        raise ConfigError(f"neuron.{key}", value, f"must be a finite number {bounds}")


@dataclass
class CubaConfig(NeuronConfig):
    """SLAYER's CUBA LIF: its schema, and its ranges."""

    threshold: Number = "???"  # type: ignore[assignment]
    current_decay: Number = "???"  # type: ignore[assignment]
    voltage_decay: Number = "???"  # type: ignore[assignment]
    tau_grad: Number = "???"  # type: ignore[assignment]
    scale_grad: Number = "???"  # type: ignore[assignment]

    def __post_init__(self):
        super().__post_init__()
        from .neuron import WEIGHT_SCALE  # (torch: building a model needs it anyway)

        _in("threshold", self.threshold, 0, low_open=True)
        _in("current_decay", self.current_decay, 0, 1)
        _in("voltage_decay", self.voltage_decay, 0, 1)
        _in("tau_grad", self.tau_grad, 0, low_open=True)
        _in("scale_grad", self.scale_grad, 0, low_open=True)
        if self.mode == "exact" and int(self.threshold * WEIGHT_SCALE) <= 0:
            raise ConfigError("neuron.threshold", self.threshold,
                              f"must be >= 1/{WEIGHT_SCALE} with neuron.mode=exact (lava's weight grid)")


@NEURONS.register("cuba", config=CubaConfig)
class Cuba:
    """SLAYER's CUBA LIF (snnstudy.model.neuron.CubaLIF), float or lava-exact numerics."""

    @staticmethod
    def from_config(cfg: CubaConfig):
        from .neuron import CubaParams

        return CubaParams(threshold=float(cfg.threshold), current_decay=float(cfg.current_decay),
                          voltage_decay=float(cfg.voltage_decay), tau_grad=float(cfg.tau_grad),
                          scale_grad=float(cfg.scale_grad), mode=str(cfg.mode))


def __getattr__(name: str):
    """``SteppedNeuron``, ``StepParams`` and ``cuba_only`` (snnstudy.model.stepped, which needs
    torch) are found here too, where a plugin author looks for them."""
    if name in ("SteppedNeuron", "StepParams", "cuba_only"):
        from . import stepped

        return getattr(stepped, name)
    raise AttributeError(name)
