"""The base of a neuron model written one time step at a time (a plugin's neuron subclasses it;
see ``snnstudy.model.neuron_models``)."""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from snnstudy.errors import ConfigError

from .blocks import Neuron, delay_shift
from .neuron import CubaLIF


def cuba_only(net: nn.Module) -> bool:
    """Whether every neuron of ``net`` is CUBA LIF: what the exact engines and exporters (the
    event-driven engine, Lava netx, NIR) can run or write; other models train and infer densely."""
    return all(isinstance(m.neuron, CubaLIF) for m in net.modules() if isinstance(getattr(m, "neuron", None), nn.Module))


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
    def from_config(cls, cfg: Any) -> StepParams:
        options = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else {k: cfg[k] for k in cfg}
        if str(options.get("mode", "float")) != "float":
            raise ConfigError("neuron.mode", str(options["mode"]), f"the {cls.__name__} neuron model runs float only")
        return StepParams(cls, options)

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
