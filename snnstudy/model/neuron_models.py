"""Neuron models by name: the ``neuron`` config picks one (``neuron.name``) from ``NEURONS``.

A registered model turns its config into params (the blocks' ``NeuronParams``: a ``mode`` and
a ``layer(num_channels, norm)`` that makes one block's ``Neuron``). CUBA LIF is built in; a
second model is one class plus one yaml, e.g.::

    @NEURONS.register("leaky")
    class Leaky(SteppedNeuron):
        def reset(self, z0):                   # the state before the first step
            return torch.zeros_like(z0)

        def step(self, v, z):                  # one time step: (spikes, next state)
            v = self.options["decay"] * v + z
            s = spike_fn(v - self.options["threshold"])
            return s, v * (1 - s)

    # conf/neuron/leaky.yaml
    name: leaky
    threshold: 1.0
    decay: 0.7
    dropout: 0.1
    norm: none
    mode: float
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import nn

from snnstudy.errors import ConfigError
from snnstudy.registry import Registry
from snnstudy.schema import check_range

from .blocks import Neuron, NeuronParams, delay_shift
from .neuron import MODES, WEIGHT_SCALE, CubaLIF, CubaParams


class NeuronModel(Protocol):
    """A registered neuron model: makes its params from the ``neuron`` config (and checks it)."""

    def from_config(self, cfg: Mapping) -> NeuronParams: ...


NEURONS: Registry[NeuronModel] = Registry("neuron model", "neuron.name")


def neuron_params(cfg: Mapping) -> NeuronParams:
    """The params of the model ``neuron.name`` names (``cuba`` when unnamed), from the config:
    the one place a ``neuron`` config becomes params."""
    return NEURONS.get(str(cfg.get("name") or "cuba")).from_config(cfg)


def cuba_only(net: nn.Module) -> bool:
    """Whether every neuron of ``net`` is CUBA LIF: what the exact engines and exporters (the
    event-driven engine, Lava netx, NIR) can run or write; other models train and infer densely."""
    return all(isinstance(m.neuron, CubaLIF) for m in net.modules() if isinstance(getattr(m, "neuron", None), nn.Module))


@NEURONS.register("cuba")
class Cuba:
    """SLAYER's CUBA LIF (snnstudy.model.neuron.CubaLIF), float or lava-exact numerics."""

    @staticmethod
    def from_config(cfg: Mapping) -> CubaParams:
        check_range(cfg, "threshold", "neuron", 0, low_open=True)
        check_range(cfg, "current_decay", "neuron", 0, 1)
        check_range(cfg, "voltage_decay", "neuron", 0, 1)
        check_range(cfg, "tau_grad", "neuron", 0, low_open=True)
        check_range(cfg, "scale_grad", "neuron", 0, low_open=True)
        mode = str(cfg.get("mode", "float"))
        if mode not in MODES:
            raise ConfigError("neuron.mode", mode, f"choose one of {list(MODES)}")
        if mode == "exact" and int(float(cfg["threshold"]) * WEIGHT_SCALE) <= 0:
            raise ConfigError("neuron.threshold", cfg["threshold"],
                              f"must be >= 1/{WEIGHT_SCALE} with neuron.mode=exact (lava's weight grid)")
        return CubaParams(threshold=float(cfg["threshold"]), current_decay=float(cfg["current_decay"]),
                          voltage_decay=float(cfg["voltage_decay"]), tau_grad=float(cfg["tau_grad"]),
                          scale_grad=float(cfg["scale_grad"]), mode=mode)


class SteppedNeuron(nn.Module, ABC):
    """Base of a neuron model written one time step at a time.

    ``reset(z0)`` gives the state before the first step (``z0``: the synaptic input of step 0,
    for its shape), ``step(state, z_t)`` returns ``(spikes_t, next state)`` and must be
    differentiable (a surrogate gradient) for the network to train. This class runs the loop
    over time, the dropout mask and the output delay. Float numerics only, no norm, no fused
    pool; ``self.options`` holds the model's ``neuron`` config.
    """

    mode = "float"

    def __init__(self, options: Mapping, num_channels: int | None = None, norm: bool = False) -> None:
        super().__init__()
        if norm:
            raise ConfigError("neuron.norm", "mean_only", f"the {type(self).__name__} neuron model has no norm; "
                                                          f"set neuron.norm=none")
        self.options = dict(options)
        self.num_channels = num_channels

    @classmethod
    def from_config(cls, cfg: Mapping) -> StepParams:
        if str(cfg.get("mode", "float")) != "float":
            raise ConfigError("neuron.mode", str(cfg["mode"]), f"the {cls.__name__} neuron model runs float only")
        return StepParams(cls, {k: cfg[k] for k in cfg})

    @abstractmethod
    def reset(self, z0: torch.Tensor) -> Any:
        """The state before the first time step."""

    @abstractmethod
    def step(self, state: Any, z: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """One time step: the spikes for synaptic input ``z`` and the next state."""

    def forward(self, z: torch.Tensor, delay: bool = False, mask: torch.Tensor | None = None,
                pool: tuple[int, float] | None = None, consume: bool = False) -> torch.Tensor:
        if pool is not None:
            raise ValueError(f"{type(self).__name__} has no fused pool (fusable() is False)")
        state = self.reset(z[..., 0])
        spikes = []
        for t in range(z.shape[-1]):
            s, state = self.step(state, z[..., t])
            spikes.append(s)
        out = torch.stack(spikes, dim=-1)
        if mask is not None:
            out = out * mask.to(out.dtype).unsqueeze(-1)
        return delay_shift(out) if delay else out

    def fusable(self, z: torch.Tensor, pool_kernel: int = 0) -> bool:
        return False


@dataclass(frozen=True)
class StepParams:
    """A SteppedNeuron model's params: its class and its config; one layer per block."""

    model: type[SteppedNeuron]
    options: Mapping = field(default_factory=dict)
    mode: str = "float"

    def layer(self, num_channels: int | None = None, norm: bool = False) -> Neuron:
        return self.model(self.options, num_channels, norm)
