"""The CUBA neuron's float-mode time recurrences, and the fused neuron kernel of both modes.

The recurrences are hand-written ``torch.autograd.Function``s so that autograd records one node
per layer instead of ~5 per time step, and the backward is exactly SLAYER's (reset ignored,
surrogate on the pre-reset voltage). Time is the last axis: ``(N, C, ..., T)``. ``params`` is
the layer's ``CubaParams`` (not imported: that module builds on this one).
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from .. import buffers
from ..neuron.base import STATE_SCALE
from ..neuron.norm import NormLink
from .common import (
    channels_last_step,
    dtype_suffix,
    native_call,
    native_for,
    native_scan,
    saved_once,
    step_dims,
    time_last_empty,
    time_major,
)


def surrogate(v: torch.Tensor, params) -> torch.Tensor:
    """SLAYER's spike-derivative kernel ``scale/(2 tau) exp(-|v - theta|/tau)``."""
    tau = params.surrogate_tau
    out = (v - params.spike_threshold).abs_()
    return out.mul_(-1.0 / tau).exp_().mul_(params.surrogate_scale / (2 * tau))


def _scan_(out: torch.Tensor, x: torch.Tensor, a: float, reverse: bool = False) -> torch.Tensor:
    """Fill ``out[t] = a * out[t -/+ 1] + x[t]`` in place; ``out`` may alias ``x``."""
    steps = range(x.shape[-1] - 1, -1, -1) if reverse else range(x.shape[-1])
    prev = None
    for t in steps:
        o = out[..., t]
        if prev is None or a == 0.0:
            if o.data_ptr() != x[..., t].data_ptr():
                o.copy_(x[..., t])
        else:
            torch.add(x[..., t], prev, alpha=a, out=o)
        prev = o
    return out


class LeakyIntegrator(torch.autograd.Function):
    """Linear recurrence ``y[t] = a y[t-1] + x[t]``; backward is the same scan reversed."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, a: float) -> torch.Tensor:
        ctx.a = float(a)
        lib = native_for(x)
        if lib is not None:
            return native_scan(lib, x, ctx.a, reverse=False)
        return _scan_(torch.empty_like(x), x, ctx.a)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        lib = native_for(grad)
        if lib is not None:
            return native_scan(lib, grad, ctx.a, reverse=True), None
        return _scan_(torch.empty_like(grad), grad, ctx.a, reverse=True), None


def _surrogate_grad(v: torch.Tensor, params, grad_spikes: torch.Tensor, delay: bool) -> torch.Tensor:
    """``surrogate(v) * g_s`` (with the 1-step delay: the spike of step t is output t+1)."""
    g = surrogate(v, params)
    if delay:
        g[..., :-1].mul_(grad_spikes[..., 1:])
        g[..., -1] = 0
    else:
        g.mul_(grad_spikes)
    return g


class SpikingVoltage(torch.autograd.Function):
    """Voltage recurrence with threshold and hard reset; returns (spikes, pre-reset voltage).

    Backward follows SLAYER: the reset is ignored, so ``g_v[t] = surrogate(v[t]) g_s[t] +
    a_v g_v[t+1]`` and ``g_u = g_v``. The voltage output is for inspection only (no gradient).
    ``delay=True`` emits the spikes already shifted by lava's 1-step output delay, which saves
    the blocks a full copy forward and backward.
    """

    @staticmethod
    def forward(ctx, u: torch.Tensor, params, delay: bool = False):
        a = params.retain_voltage
        theta = params.spike_threshold
        ctx.params, ctx.delay = params, delay
        lib = native_for(u)
        if lib is not None:
            v, spikes = native_call(lib, "float_voltage_fwd", u, a, theta, int(delay), outputs=2)
            ctx.save_for_backward(v)
            ctx.mark_non_differentiable(v)
            return spikes, v
        v = torch.empty_like(u)
        state = torch.zeros_like(u[..., 0])  # post-reset voltage of the previous step
        keep = torch.empty_like(state)  # float 0/1: a bool mask costs a cast per step
        for t in range(u.shape[-1]):
            vt = v[..., t]
            torch.add(u[..., t], state, alpha=a, out=vt)
            torch.lt(vt, theta, out=keep)
            torch.mul(vt, keep, out=state)
        spikes = torch.empty_like(v)  # float 0/1 written directly, no bool temporary
        if delay:
            spikes[..., 0] = 0
            torch.ge(v[..., :-1], theta, out=spikes[..., 1:])
        else:
            torch.ge(v, theta, out=spikes)
        ctx.save_for_backward(v)
        ctx.mark_non_differentiable(v)
        return spikes, v

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_spikes: torch.Tensor, _grad_voltage: torch.Tensor):
        (v,) = ctx.saved_tensors
        params = ctx.params
        lib = native_for(v)
        # surrogate and product in torch (vectorised exp, threads), then the reverse scan in
        # C in place: scalar libm exp in the kernel cost more than the rest of the backward
        g = _surrogate_grad(v, params, grad_spikes, ctx.delay)
        if lib is not None and grad_spikes.dtype == v.dtype:
            # g has v's time-major memory, so the scan runs on g itself
            return native_call(lib, "scan", g, float(params.retain_voltage), 1, in_place=True)[0], None, None
        return _scan_(g, g, params.retain_voltage, reverse=True), None, None


def _spike_buffer(ut: torch.Tensor, cl: bool, pool, ocf: bool):
    """FusedNeuron's output (time-major): the spikes, or with ``pool`` their (k, scale) sums."""
    n, steps, channels = ut.shape[0], ut.shape[1], ut.shape[2]
    if pool is not None:
        pk = int(pool[0])
        ph, pw = ut.shape[-2:]
        if cl:
            return buffers.empty((n, steps, ph // pk, pw // pk, channels), ut.dtype).permute(0, 1, 4, 2, 3)
        return buffers.empty((n, steps, channels, ph // pk, pw // pk), ut.dtype)
    # spikes: the next synapse keeps a uint8 copy, so they die early (not a kept buffer);
    # channels-last neurons may write them channel-first (ocf), what a Flatten reads as is
    if ocf:
        return torch.empty((n, steps, *ut.shape[2:]), dtype=ut.dtype, device=ut.device)
    return time_last_empty(ut)


def _mask_in_neuron_order(mask, ut: torch.Tensor, cl: bool, n: int, m: int):
    """The (N, M) dropout mask in the neurons' memory order (None: no dropout)."""
    if mask is None:
        return None
    mk = mask.to(ut.dtype).expand(ut[:, 0].shape)
    return (mk.permute(0, 2, 3, 1) if cl else mk).contiguous().view(n, m)


class FusedNeuron(torch.autograd.Function):
    """Norm offset, voltage, threshold, hard reset, dropout scale and the 1-step delay in one C
    pass forward and one backward (surrogate, dropout, reverse scan and the batch mean's
    gradient), on time-major memory. Same values as the unfused ops (float mode: up to the
    order of float additions in the mean's gradient; exact mode: forward bit for bit).

    ``offset``: per-channel tensor subtracted from u (None: no norm). ``norm_grad``: the offset is
    the batch mean of u, so backward subtracts ``inside * mean_c(g)``. ``mask``: (N, M) scaled
    dropout mask applied to the spikes (None: no dropout). ``pool``: None, or ``(k, scale)`` of a
    following sum pool, whose output (N, C, H/k, W/k, T) is then returned instead of the
    spikes, so the full-size spike tensor is never stored. Returns only the spikes: the saved
    voltage is the one large saved tensor, and backward overwrites it with the gradient (so the
    graph cannot be run backward twice).
    """

    @staticmethod
    def forward(ctx, u, params, offset, inside, mask, norm_grad: bool, delay: bool, pool, lib,
                consume: bool = False, qcur: bool = False, link: NormLink | None = None,
                channels_first: bool = False):
        ut = time_major(u)
        cl = channels_last_step(ut)
        if not cl and not ut[0, 0].is_contiguous():
            ut = ut.contiguous()
        n, steps, m = step_dims(ut)
        channels = ut.shape[2]
        per_channel = 1 if cl else m // channels  # channel of neuron i: (i // per_channel) % channels
        pk, ph, pw, pscale = 0, 0, 0, 1.0
        if pool is not None:
            pk, pscale = int(pool[0]), float(pool[1])
            ph, pw = ut.shape[-2:]
        ocf = bool(channels_first and cl and pool is None)
        st = _spike_buffer(ut, cl, pool, ocf)
        # a consumed u (the caller's own temporary, saved by no one) holds its voltage in place:
        # the kernel reads each u[t] just before writing v[t] there (one large buffer fewer)
        owns = consume and ut.storage_offset() == 0 and \
            ut.untyped_storage().nbytes() == ut.numel() * ut.element_size()
        vt = ut if owns else buffers.empty_like(ut)
        off = None if offset is None else offset.to(ut.dtype).contiguous()
        mk = _mask_in_neuron_order(mask, ut, cl, n, m)
        getattr(lib, f"neuron_fwd_{dtype_suffix(ut)}")(
            ut.data_ptr(), None if off is None else off.data_ptr(), None if mk is None else mk.data_ptr(),
            vt.data_ptr(), st.data_ptr(), n, steps, m, per_channel, channels, int(params.exact),
            float(params.retain_voltage), float(params.spike_threshold),
            STATE_SCALE - params.voltage_decay_int, params.threshold_int, int(delay), pk, ph, pw, pscale,
            int(cl), int(qcur), int(ocf), torch.get_num_threads())
        ctx.params, ctx.delay, ctx.norm_grad, ctx.lib = params, bool(delay), bool(norm_grad), lib
        ctx.link = link if norm_grad else None
        ctx.per_channel, ctx.has_mask, ctx.has_inside = per_channel, mk is not None, inside is not None
        ctx.pool, ctx.consumed, ctx.cl, ctx.channels, ctx.ocf = (pk, ph, pw, pscale), False, cl, channels, ocf
        ctx.out_layout = (tuple(st.shape), tuple(st.stride()))
        ins = None if inside is None else inside.to(ut.dtype).contiguous()
        ctx.save_for_backward(vt, *([mk] if mk is not None else []), *([ins] if ins is not None else []))
        return st.movedim(1, -1)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        vt, mk, ins = saved_once(ctx, "FusedNeuron", 1)
        gs = grad_out.to(vt.dtype).movedim(-1, 1)
        shape, stride = ctx.out_layout
        if tuple(gs.stride()) != stride:  # the kernel reads it in the spikes' memory layout
            gs = torch.empty_strided(shape, stride, dtype=vt.dtype, device=vt.device).copy_(gs)
        p = ctx.params
        n, steps, m = step_dims(vt)
        pk, ph, pw, pscale = ctx.pool
        g = vt  # in place: each voltage is read once, just before its gradient is written
        sub = None if ctx.link is None else vt.new_empty(ctx.channels)  # deferred to the synapse
        getattr(ctx.lib, f"neuron_bwd_{dtype_suffix(vt)}")(
            vt.data_ptr(), gs.data_ptr(), None if mk is None else mk.data_ptr(), g.data_ptr(), n, steps, m,
            ctx.per_channel, ctx.channels, float(p.retain_voltage), float(p.spike_threshold),
            float(p.surrogate_tau), float(p.surrogate_scale / (2 * p.surrogate_tau)), int(ctx.delay),
            int(ctx.norm_grad), None if ins is None else ins.data_ptr(), pk, ph, pw, pscale, int(ctx.cl),
            None if sub is None else sub.data_ptr(), int(ctx.ocf), torch.get_num_threads())
        if sub is not None:
            ctx.link.grad_offset = sub
        return g.movedim(1, -1), None, None, None, None, None, None, None, None, None, None, None, None
