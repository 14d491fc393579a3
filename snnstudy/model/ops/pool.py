"""The sum pool's synapse as one autograd node."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable


class SumPool(torch.autograd.Function):
    """``scale * sum`` over k x k windows (stride k) of (N*T, C, H, W). Unlike ``avg_pool2d``
    under autograd it saves nothing: the backward is the gradient spread back over each window."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, k: int, scale: float) -> torch.Tensor:
        ctx.k, ctx.scale, ctx.in_hw = k, scale, x.shape[-2:]
        # divisor_override=1 turns avg_pool into an exact sum (no 1/k^2 rounding).
        y = F.avg_pool2d(x, k, stride=k, divisor_override=1)
        return y.mul_(scale) if scale != 1.0 else y

    @staticmethod
    @once_differentiable
    def backward(ctx, g: torch.Tensor):
        k, (h, w) = ctx.k, ctx.in_hw
        if ctx.scale != 1.0:
            g = g * ctx.scale
        nt, c, ho, wo = g.shape
        gx = g[:, :, :, None, :, None].expand(nt, c, ho, k, wo, k).reshape(nt, c, ho * k, wo * k)
        if ho * k != h or wo * k != w:
            gx = F.pad(gx, (0, w - wo * k, 0, h - ho * k))
        return gx, None, None
