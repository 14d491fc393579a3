"""Exact mode: lava-dl's fixed-point CUBA recurrences.

States are int64 per step (lava uses int32; the wider type only differs where lava would
overflow). Every rounding is straight-through in backward, which uses the same scans as float
mode with the quantized retained fractions. ``params`` is the layer's ``CubaParams``.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ..neuron.base import STATE_SCALE
from .common import native_call, native_for
from .neuron import LeakyIntegrator, SpikingVoltage

#: Round-toward-zero right shift by 12 == truncating integer division by this.
_SHIFT = 4096


def _rstz_mul(state: torch.Tensor, keep: int) -> torch.Tensor:
    """``sign(x) * (|x * keep| >> 12)``: truncating division by 4096."""
    return torch.div(state * keep, _SHIFT, rounding_mode="trunc")


def exact_current_forward(
    z: torch.Tensor, params, state: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``U[t] = rstz(U[t-1] (4096 - Dc)) + trunc(4096 z[t])``; returns (U/4096 in z's dtype, U[T-1]).

    ``state`` is the integer U of the step before (None: zero)."""
    keep = STATE_SCALE - params.current_decay_int
    lib = native_for(z) if state is None else None
    if lib is not None:
        out = native_call(lib, "exact_current_fwd", z, keep)[0]
        return out, (out[..., -1] * STATE_SCALE).to(torch.int64)
    dtype = z.dtype if z.is_floating_point() else torch.get_default_dtype()
    out = torch.empty(z.shape, dtype=dtype, device=z.device)
    u_state = state
    for t in range(z.shape[-1]):
        zi = (z[..., t] * STATE_SCALE).to(torch.int64)  # float -> int truncates toward zero
        u_state = zi if (u_state is None or keep == 0) else _rstz_mul(u_state, keep) + zi
        out[..., t].copy_(u_state).div_(STATE_SCALE)  # exact: int -> float, then a power of 2
    if u_state is None:
        u_state = torch.zeros(z.shape[:-1], dtype=torch.int64, device=z.device)
    return out, u_state


def exact_voltage_forward(
    u: torch.Tensor, params, state: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``V[t] = rstz(Vs[t-1] (4096 - Dv)) + trunc(4096 u[t])``, spike iff ``V > threshold_int``,
    hard reset ``Vs = 0``. Returns (pre-reset V/4096, post-reset integer state after the last step).
    """
    keep = STATE_SCALE - params.voltage_decay_int
    theta = params.threshold_int
    v = torch.empty_like(u)
    vs = state
    for t in range(u.shape[-1]):
        ui = (u[..., t] * STATE_SCALE).to(torch.int64)
        vt = ui if (vs is None or keep == 0) else _rstz_mul(vs, keep) + ui
        v[..., t].copy_(vt).div_(STATE_SCALE)
        vs = vt.masked_fill(vt > theta, 0)
    if vs is None:
        vs = torch.zeros(u.shape[:-1], dtype=torch.int64, device=u.device)
    return v, vs


def spikes_from_voltage(v: torch.Tensor, params, delay: bool) -> torch.Tensor:
    """Float 0/1 spikes ``v >= theta + eps`` (exact mode: ``V > threshold_int``, the same for the
    dyadic ``v = V/4096``), optionally shifted one step later."""
    level = params.threshold_int / STATE_SCALE if params.exact else params.spike_threshold
    compare = torch.gt if params.exact else torch.ge
    spikes = torch.empty_like(v)
    if delay:
        spikes[..., 0] = 0
        compare(v[..., :-1], level, out=spikes[..., 1:])
    else:
        compare(v, level, out=spikes)
    return spikes


class ExactCurrent(torch.autograd.Function):
    """Fixed-point current integrator; backward ``g[t] = a g[t+1] + g_out[t]``, a = (4096-Dc)/4096."""

    @staticmethod
    def forward(ctx, z: torch.Tensor, params) -> torch.Tensor:
        ctx.a = params.retain_current
        return exact_current_forward(z, params)[0]

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        if ctx.a == 0.0:
            return grad, None
        return LeakyIntegrator.backward(ctx, grad)


class ExactSpikingVoltage(torch.autograd.Function):
    """Fixed-point voltage with threshold and hard reset; backward as ``SpikingVoltage``."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, params, delay: bool = False):
        ctx.params, ctx.delay = params, delay
        lib = native_for(u)
        if lib is not None:
            v, spikes = native_call(lib, "exact_voltage_fwd", u, STATE_SCALE - params.voltage_decay_int,
                                    params.threshold_int, int(delay), outputs=2)
            ctx.save_for_backward(v)
            ctx.mark_non_differentiable(v)
            return spikes, v
        v, _ = exact_voltage_forward(u, params)
        spikes = spikes_from_voltage(v, params, delay)
        ctx.save_for_backward(v)
        ctx.mark_non_differentiable(v)
        return spikes, v

    backward = SpikingVoltage.backward
