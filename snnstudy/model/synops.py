"""Synaptic operations of one sample: what makes an event-driven latency figure comparable
across machines (``ns_per_synop`` = latency / synops).

Counted as NeuroBench counts effective operations: for every layer with synapses, each nonzero
input at each time step times the synapses it drives (an accumulate for a spike; a
multiply-accumulate for a graded input, such as event counts into the input pool). The sum
pools are counted too: they are lava Pool blocks, synapses of a fixed weight, and the event
engine scatters their inputs like any other layer's. The counts come from the exact-mode
network, whose spikes are the event engine's (bit for bit), run block by block.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from .blocks import Conv, Dense, Flatten, Pool


@dataclass(frozen=True)
class SynOps:
    """Per sample (the mean over the samples given): effective synaptic operations in all and
    per layer, and each spiking layer's output rate (spikes per neuron and step)."""

    total: float
    layers: dict[str, float] = field(default_factory=dict)
    rates: dict[str, float] = field(default_factory=dict)
    input_events: float = 0.0


def _conv_fanout(h: int, w: int, kernel: int, padding: int) -> torch.Tensor:
    """(H, W): how many output positions each input position feeds (fewer near the borders)."""
    ho, wo = h + 2 * padding - kernel + 1, w + 2 * padding - kernel + 1
    ones = torch.ones(1, 1, ho, wo, dtype=torch.float64)
    return F.conv_transpose2d(ones, torch.ones(1, 1, kernel, kernel, dtype=torch.float64), padding=padding)[0, 0]


def _layer_ops(block, inp: torch.Tensor) -> float:
    """Effective synaptic operations of ``block`` on its input ``inp`` (all samples)."""
    active = inp != 0
    if isinstance(block, Pool):
        k = block.kernel
        ho, wo = inp.shape[2] // k, inp.shape[3] // k
        return float(active[:, :, : ho * k, : wo * k].sum())
    if isinstance(block, Conv):
        per_position = active.sum(dim=(0, 1, 4), dtype=torch.float64)  # (H, W)
        fanout = _conv_fanout(inp.shape[2], inp.shape[3], block.kernel, block.padding)
        return float(block.out_channels * (per_position * fanout).sum())
    if isinstance(block, Dense):
        return float(block.out_features * active.sum())
    return 0.0


def count(net, x: torch.Tensor) -> SynOps:
    """The synaptic operations of the exact-mode twin of ``net`` (an SCNN) on ``x`` (N, C, H, W, T),
    per sample."""
    from .event import as_exact

    exact = as_exact(net).eval()
    n = x.shape[0]
    layers: dict[str, float] = {}
    rates: dict[str, float] = {}
    blocks = [*exact.features.named_children(), *exact.head.named_children()]
    with torch.no_grad():
        out = x
        for i, (name, block) in enumerate(blocks):
            if isinstance(block, Flatten):
                out = block(out)
                continue
            layers[name] = _layer_ops(block, out) / n
            if i == 0 and isinstance(block, Pool):
                out = block.activate(block.synapse_raw(out, torch.float32))
            else:
                out = block(out if out.is_floating_point() else out.to(torch.float32))
            rates[name] = float(out.float().mean())
    return SynOps(total=sum(layers.values()), layers=layers, rates=rates,
                  input_events=float(x.to(torch.float32).sum()) / n)
