"""Zero-skipping convolution of spike frames, alone and fused with the CUBA neuron after it.

Frames are (F, C, H, W) with F = N*T (time folded into the batch), channel-first or
channels-last per frame; the C kernels loop over the non-zero inputs only (see conv.c).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from .. import buffers
from ..neuron.base import STATE_SCALE
from ..neuron.norm import NormLink
from .common import dtype_suffix, keep_spikes, saved_once


def frames_layout(x: torch.Tensor) -> int | None:
    """x (F, C, H, W): 1 if each frame is channels-last (H, W, C) in memory, 0 if (C, H, W), None
    if the frames are not dense and back to back (then the kernel cannot read it)."""
    f, c, h, w = x.shape
    if x.stride(0) != c * h * w and f > 1:
        return None
    if x[0].is_contiguous():
        return 0
    if x[0].permute(1, 2, 0).is_contiguous():
        return 1
    return None


class SpikeConv(torch.autograd.Function):
    """Stride-1 conv2d of mostly-zero frames (F, C, H, W) whose forward and weight gradient loop
    over the non-zero inputs only (C kernels); the input gradient is the dense one. Output and
    its gradient are channels-last, like oneDNN's convolution on channels-last input."""

    @staticmethod
    def forward(ctx, x, w, padding: int, lib, cl: int, link: NormLink | None = None, packed=None):
        f, c, h, wd = x.shape
        o, _, k, _ = w.shape
        ho, wo = h + 2 * padding - k + 1, wd + 2 * padding - k + 1
        wt = w.detach().flip(3).permute(1, 2, 3, 0).contiguous()
        y = x.new_empty((f, ho, wo, o))
        csum = None if link is None else torch.zeros(o, dtype=torch.float64)
        getattr(lib, f"spike_conv_fwd_{dtype_suffix(x)}")(
            x.data_ptr(), wt.data_ptr(), y.data_ptr(), f, c, h, wd, o, k, padding, cl,
            None if csum is None else csum.data_ptr(), int(link is not None and link.quantized),
            torch.get_num_threads())
        if link is not None:
            link.channel_sum, link.count, link.grad_offset = csum, f * ho * wo, None
        ctx.padding, ctx.lib, ctx.cl, ctx.link = padding, lib, cl, link
        kept, ctx.xmeta = keep_spikes(x, packed)
        ctx.save_for_backward(kept, w)
        return y.permute(0, 3, 1, 2)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, w = ctx.saved_tensors
        gl = g.permute(0, 2, 3, 1)
        if not gl.is_contiguous():
            gl = gl.contiguous()
        # the neuron may have left its batch mean's gradient (per output channel) to us
        m = None if ctx.link is None else ctx.link.grad_offset
        if ctx.link is not None:
            ctx.link.grad_offset = None
        gx, gw = _spike_conv_grads(ctx.lib, x, ctx.xmeta, w, gl, ctx.padding, ctx.cl, m, ctx.needs_input_grad[:2])
        return gx, gw, None, None, None, None, None


def _spike_conv_grads(lib, x, xmeta, w, gl, pad: int, cl: int, m, needs):
    """Input and weight gradients of the zero-skipping conv for the output gradient gl (F, Ho,
    Wo, O) contiguous, minus ``m`` (per output channel, or None): the true output gradient is
    gl - m, and both gradients are linear in it, so m comes off the small results instead.
    x: the saved input, or with ``xmeta`` its uint8 copy (see keep_spikes)."""
    f, c, h, wd = x.shape if xmeta is None else xmeta[0]
    o, _, k, _ = w.shape
    ho, wo = h + 2 * pad - k + 1, wd + 2 * pad - k + 1
    gx = gw = None
    if needs[0]:  # the input gradient reads only the input's layout: an untouched buffer will do
        like = x if xmeta is None else torch.empty_strided(xmeta[0], xmeta[1], dtype=xmeta[2])
        gx = torch.ops.aten.convolution_backward(gl.permute(0, 3, 1, 2), like, w, None, [1, 1], [pad] * 2,
                                                 [1, 1], False, [0, 0], 1, [True, False, False])[0]
        if m is not None:  # minus conv_transpose(m): the same (C, H, W) for every frame
            ones = m.to(w.dtype).view(1, o, 1, 1).expand(1, o, ho, wo)
            # in gx's own memory layout (channels-last): a broadcast across layouts is 3x slower
            gx.sub_(torch.empty_like(gx[:1]).copy_(F.conv_transpose2d(ones, w.detach(), padding=pad)))
    if needs[1]:
        dwt = w.new_empty((c, k, k, o))
        xsum = None if m is None else torch.empty((c, h, wd), dtype=torch.float64)  # x over the frames
        getattr(lib, f"spike_conv_wgrad_{dtype_suffix(w)}")(
            None if xmeta else x.data_ptr(), gl.data_ptr(), dwt.data_ptr(), f, c, h, wd, o, k, pad, cl,
            None if xsum is None else xsum.data_ptr(), x.data_ptr() if xmeta else None, torch.get_num_threads())
        gw = dwt.permute(3, 0, 1, 2).flip(3)
        if m is not None:  # minus m[o] times each tap's input sum over the outputs it reaches
            gw = gw - (m.double().view(o, 1, 1, 1) * tap_sums(xsum, pad, ho, wo).unsqueeze(0)).to(gw.dtype)
    return gx, gw


def tap_sums(xsum: torch.Tensor, pad: int, ho: int, wo: int) -> torch.Tensor:
    """(C, k, k): for each weight tap, the sum of the inputs (x summed over frames, (C, H, W)) it
    multiplies over all output positions."""
    xp = F.pad(xsum, (pad, pad, pad, pad))
    return F.conv2d(xp.unsqueeze(1), xp.new_ones((1, 1, ho, wo)))[:, 0]


class SpikeConvNeuron(torch.autograd.Function):
    """The zero-skipping conv and the CUBA neuron after it (and the neuron's sum pool) in one C
    pass per sample and step: the synaptic input z is never stored (see conv_neuron_fwd in
    conv.c). Backward: the fused neuron backward on the saved voltage (in place), the norm's
    gradient left to the conv's gradients (see _spike_conv_grads). Returns the spikes, or their
    pooled sums, time-last (N, O, Ho', Wo', T) with time-major channels-last memory."""

    @staticmethod
    def forward(ctx, x, w, params, padding: int, cl: int, n: int, offset, inside, mask, norm_grad: bool,
                pool, lib, packed=None, graph: bool = True):
        f, c, h, wd = x.shape
        o, _, k, _ = w.shape
        steps = f // n
        ho, wo = h + 2 * padding - k + 1, wd + 2 * padding - k + 1
        pk, pscale = (0, 1.0) if pool is None else (int(pool[0]), float(pool[1]))
        wt = w.detach().flip(3).permute(1, 2, 3, 0).contiguous()
        # the voltage is saved for backward only: without a graph it is not even written
        v = buffers.empty((n, steps, ho, wo, o), x.dtype) if graph else None
        st = buffers.empty((n, steps, ho // pk, wo // pk, o) if pk else (n, steps, ho, wo, o), x.dtype)
        off = None if offset is None else offset.to(x.dtype).contiguous()
        mk = None if mask is None else mask.to(x.dtype).contiguous()
        getattr(lib, f"conv_neuron_fwd_{dtype_suffix(x)}")(
            x.data_ptr(), wt.data_ptr(), n, steps, c, h, wd, o, k, padding, cl,
            None if off is None else off.data_ptr(), None if mk is None else mk.data_ptr(),
            None if v is None else v.data_ptr(), st.data_ptr(),
            int(params.exact), float(params.retain_voltage), float(params.spike_threshold),
            STATE_SCALE - params.voltage_decay_int, params.threshold_int, 1, pk, pscale, int(params.exact),
            torch.get_num_threads())
        ctx.params, ctx.padding, ctx.cl, ctx.lib, ctx.norm_grad = params, padding, cl, lib, bool(norm_grad)
        ctx.pool, ctx.shape, ctx.has_mask, ctx.has_inside = (pk, pscale), (ho, wo, o), mk is not None, inside is not None
        ins = None if inside is None else inside.to(x.dtype).contiguous()
        kept, ctx.xmeta = keep_spikes(x, packed)
        if v is None:
            return st.permute(0, 4, 2, 3, 1)
        ctx.save_for_backward(kept, w, v, *([mk] if mk is not None else []), *([ins] if ins is not None else []))
        ctx.consumed = False
        return st.permute(0, 4, 2, 3, 1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        x, w, v, mk, ins = saved_once(ctx, "SpikeConvNeuron", 3)
        p = ctx.params
        n, steps = v.shape[:2]
        ho, wo, o = ctx.shape
        pk, pscale = ctx.pool
        gs = grad_out.permute(0, 4, 2, 3, 1)
        if not gs.is_contiguous():
            gs = gs.contiguous()
        sub = v.new_empty(o) if ctx.norm_grad else None
        if not ctx.needs_input_grad[0]:  # the weight gradient alone: from each gradient frame as it is made
            return SpikeConvNeuron._weight_grad_only(ctx, x, w, v, gs, mk, ins, sub)
        getattr(ctx.lib, f"neuron_bwd_{dtype_suffix(v)}")(
            v.data_ptr(), gs.data_ptr(), None if mk is None else mk.data_ptr(), v.data_ptr(), n, steps, ho * wo * o,
            1, o, float(p.retain_voltage), float(p.spike_threshold), float(p.surrogate_tau),
            float(p.surrogate_scale / (2 * p.surrogate_tau)), 1, int(ctx.norm_grad),
            None if ins is None else ins.data_ptr(), pk, ho, wo, pscale, 1,
            None if sub is None else sub.data_ptr(), 0, torch.get_num_threads())
        gl = v.view(n * steps, ho, wo, o)
        gx, gw = _spike_conv_grads(ctx.lib, x, ctx.xmeta, w, gl, ctx.padding, ctx.cl, sub, ctx.needs_input_grad[:2])
        return gx, gw, None, None, None, None, None, None, None, None, None, None, None, None

    @staticmethod
    def _weight_grad_only(ctx, x, w, v, gs, mk, ins, sub):
        """conv_neuron_bwd_wgrad (conv.c): the neuron's backward and the weight gradient in one
        pass per sample; no gradient tensor of the neuron's size is stored."""
        p = ctx.params
        n, steps = v.shape[:2]
        ho, wo, o = ctx.shape
        f, c, h, wd = x.shape if ctx.xmeta is None else ctx.xmeta[0]
        k, pad = w.shape[2], ctx.padding
        pk, pscale = ctx.pool
        packed = ctx.xmeta is not None
        dwt = w.new_empty((c, k, k, o))
        xsum = torch.empty((c, h, wd), dtype=torch.float64) if sub is not None else None
        if ctx.needs_input_grad[1]:
            getattr(ctx.lib, f"conv_neuron_bwd_wgrad_{dtype_suffix(v)}")(
                None if packed else x.data_ptr(), x.data_ptr() if packed else None, v.data_ptr(), gs.data_ptr(),
                None if mk is None else mk.data_ptr(), dwt.data_ptr(), None if xsum is None else xsum.data_ptr(),
                None if sub is None else sub.data_ptr(), None if ins is None else ins.data_ptr(), n, steps, c, h, wd,
                o, k, pad, ctx.cl, float(p.retain_voltage), float(p.spike_threshold), float(p.surrogate_tau),
                float(p.surrogate_scale / (2 * p.surrogate_tau)), pk, pscale, torch.get_num_threads())
        gw = None
        if ctx.needs_input_grad[1]:
            gw = dwt.permute(3, 0, 1, 2).flip(3)
            if sub is not None:  # the batch mean's gradient, off the weight gradient (see _spike_conv_grads)
                gw = gw - (sub.double().view(o, 1, 1, 1) * tap_sums(xsum, pad, ho, wo).unsqueeze(0)).to(gw.dtype)
        return None, gw, None, None, None, None, None, None, None, None, None, None, None, None
