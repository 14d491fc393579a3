"""lava's axonal delay as an autograd node: a per-channel shift in time with a learnable delay."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def shift_channels(x: torch.Tensor, delays: torch.Tensor) -> torch.Tensor:
    """``out[:, c, ..., t] = x[:, c, ..., t - delays[c]]`` (zeros before), one pass per distinct delay."""
    out = torch.zeros_like(x)
    steps = x.shape[-1]
    for d in torch.unique(delays).tolist():
        sel = (delays == d).nonzero().flatten()
        if d >= steps:
            continue
        src = x.index_select(1, sel)
        out.index_copy_(1, sel, torch.cat([torch.zeros_like(src[..., :d]), src[..., : steps - d]], -1)
                        if d else src)
    return out


class _Shift(torch.autograd.Function):
    """Gradient to x: shifted back. Gradient to the delay: ``-sum_t g[t] (out[t] - out[t-1])``."""

    @staticmethod
    def forward(ctx, x, delay, d):
        out = shift_channels(x, d)
        ctx.delay_dtype = delay.dtype
        ctx.save_for_backward(out, d)
        return out

    @staticmethod
    def backward(ctx, g):
        out, d = ctx.saved_tensors
        steps = g.shape[-1]
        # adjoint of the shift: g_x[t] = g[t + d]
        gx = torch.flip(shift_channels(torch.flip(g, [-1]), d), [-1])
        slope = out - F.pad(out[..., :-1], (1, 0))
        dims = [0, *range(2, g.dim())]
        g_delay = -(g * slope).sum(dim=dims) if steps > 1 else torch.zeros(d.shape, dtype=g.dtype)
        return gx, g_delay.to(ctx.delay_dtype), None


def shift(x: torch.Tensor, delay: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """x shifted by the integer delays ``d`` (per channel); the gradient reaches ``delay``."""
    return _Shift.apply(x, delay, d)
