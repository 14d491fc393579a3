"""Zero-skipping dense synapse: ``x @ w.T`` for mostly-zero rows of spikes."""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from .common import dtype_suffix, keep_spikes


class SpikeLinear(torch.autograd.Function):
    """``x @ w.T`` for mostly-zero rows x (F, C) (C contiguous): forward and weight gradient loop
    over the non-zero inputs (C kernels); the input gradient is the dense ``g @ w``."""

    @staticmethod
    def forward(ctx, x, w, lib, packed=None):
        f, c = x.shape
        o = w.shape[0]
        wt = w.detach().t().contiguous()
        y = x.new_empty((f, o))
        getattr(lib, f"spike_linear_fwd_{dtype_suffix(x)}")(x.data_ptr(), wt.data_ptr(), y.data_ptr(), f, c, o,
                                                            torch.get_num_threads())
        ctx.lib = lib
        kept, ctx.xmeta = keep_spikes(x, packed)
        ctx.save_for_backward(kept, w)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, w = ctx.saved_tensors
        f, c = x.shape if ctx.xmeta is None else ctx.xmeta[0]
        o = w.shape[0]
        g = g.contiguous()
        gx = g @ w if ctx.needs_input_grad[0] else None
        gw = None
        if ctx.needs_input_grad[1]:
            dwt = w.new_empty((c, o))
            packed = ctx.xmeta is not None
            getattr(ctx.lib, f"spike_linear_wgrad_{dtype_suffix(w)}")(
                None if packed else x.data_ptr(), g.data_ptr(), dwt.data_ptr(), f, c, o,
                x.data_ptr() if packed else None, torch.get_num_threads())
            gw = dwt.t().contiguous()  # a transposed gradient slows every op after it (clamp, Adam)
        return gx, gw, None, None
