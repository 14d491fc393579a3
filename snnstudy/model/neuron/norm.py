"""The CUBA layer's mean-only batch norm: per-channel mean subtraction on the current.

Also ``NormLink``, the handshake that lets a zero-skipping conv synapse compute the norm's
batch mean and take its gradient, so the fused neuron kernel needs no extra pass for either.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from .base import Q8_MAX, Q8_MIN, Q8_STEP


def channel_dims(x: torch.Tensor) -> list[int]:
    """Every dim but the channel dim 1: what a per-channel mean reduces over."""
    return [0, *range(2, x.dim())]


def _per_channel(c: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return c.view(1, -1, *([1] * (like.dim() - 2)))


def q8_offset(mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact mode's norm offset ``clamp(q8(mu))`` and where q8(mu) is not clamped (the channels
    whose mean keeps its gradient)."""
    q = torch.round(mu / Q8_STEP) * Q8_STEP
    return q.clamp(Q8_MIN, Q8_MAX), (q >= Q8_MIN) & (q <= Q8_MAX)


class MeanCenter(torch.autograd.Function):
    """``u - mean_c(u)`` over all dims but 1, with the mean's gradient included analytically.

    Autograd would expand and divide a full-size tensor for the mean's gradient and then add it;
    here backward is one pass: ``g - mean_c(g)``. Returns (centred u, per-channel mean).
    """

    @staticmethod
    def forward(ctx, u: torch.Tensor):
        dims = channel_dims(u)
        mu = u.mean(dim=dims)
        ctx.dims = dims
        ctx.mark_non_differentiable(mu)
        return u - _per_channel(mu, u), mu

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor, _grad_mu: torch.Tensor):
        return grad - grad.mean(dim=ctx.dims, keepdim=True)


class QuantMeanCenter(torch.autograd.Function):
    """Exact mode: ``u - q8(mean_c(u))``. The mean's rounding is straight-through, so backward is
    ``g - mean_c(g)`` except in channels whose mean was clamped (there the mean has no gradient).
    Returns (centred u, unquantized per-channel mean, which is what the running mean tracks)."""

    @staticmethod
    def forward(ctx, u: torch.Tensor):
        dims = channel_dims(u)
        mu = u.mean(dim=dims)
        offset, inside = q8_offset(mu)
        ctx.dims = dims
        ctx.save_for_backward(inside)
        ctx.mark_non_differentiable(mu)
        return u - _per_channel(offset, u), mu

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor, _grad_mu: torch.Tensor):
        (inside,) = ctx.saved_tensors
        mean = grad.mean(dim=ctx.dims, keepdim=True)
        return grad - mean * _per_channel(inside.to(grad.dtype), grad)


class NormLink:
    """The batch norm's handshake between a zero-skipping conv synapse and the one neuron layer
    that consumes its output (``consume=True``, no current filter in between).

    Forward: the synapse leaves its output's per-channel sums (``channel_sum``, float64, over
    ``count`` values each; of the exact-mode current ``trunc(4096 z) / 4096`` when
    ``quantized``), so the neuron needs no pass over z for the batch mean. Backward: the neuron
    leaves the batch mean's gradient per channel (``grad_offset``) unsubtracted, and the
    synapse takes it out of its own (smaller, or weight-sized) gradients instead of a pass over
    the neuron's full-size gradient."""

    def __init__(self, quantized: bool) -> None:
        self.quantized = bool(quantized)
        self.channel_sum: torch.Tensor | None = None
        self.count = 0
        self.grad_offset: torch.Tensor | None = None
