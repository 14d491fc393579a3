"""CUBA LIF neuron with lava-dl SLAYER semantics (float mode).

Time is the last axis: ``(N, C, ..., T)``. The two time recurrences are hand-written
``torch.autograd.Function``s so that autograd records one node per layer instead of ~5 per time
step, and the backward is exactly SLAYER's (reset ignored, surrogate on the pre-reset voltage).

Tensors are processed slice by slice along the last axis *without* forcing a contiguous copy:
the blocks hand in time-last views whose memory is time-major ``(N, T, C, ...)`` (a free view of
the conv output), so each ``x[..., t]`` is contiguous per sample and outputs created with
``empty_like`` keep that layout for the next layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.autograd.function import once_differentiable

#: lava's spike threshold offset (``0.01 / 4096``). Float mode INCLUDES it, so a voltage exactly
#: at ``threshold`` does not spike, as in lava; the surrogate is centred on ``threshold + eps``.
SPIKE_EPS = 0.01 / 4096

#: Only "float" exists now; "exact" (lava fixed point) is meant to slot in as another mode.
MODES = ("float",)


@dataclass(frozen=True)
class CubaParams:
    """CUBA neuron hyper-parameters in lava-dl conventions (decays are the *lost* fraction)."""

    threshold: float = 1.25
    current_decay: float = 1.0
    voltage_decay: float = 0.3
    tau_grad: float = 0.03
    scale_grad: float = 3.0

    def __post_init__(self) -> None:
        for name in ("current_decay", "voltage_decay"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0, got {self.threshold}")
        if self.tau_grad <= 0:
            raise ValueError(f"tau_grad must be > 0, got {self.tau_grad}")

    @property
    def spike_threshold(self) -> float:
        """Float-mode comparison level: lava's ``theta + eps``."""
        return self.threshold + SPIKE_EPS

    @property
    def surrogate_tau(self) -> float:
        """lava scales the surrogate width with the threshold: ``100 * tau_grad * theta``."""
        return 100.0 * self.tau_grad * self.threshold

    @property
    def surrogate_scale(self) -> float:
        """lava's ``0.1 * scale_grad`` multiplier."""
        return 0.1 * self.scale_grad


def surrogate(v: torch.Tensor, params: CubaParams) -> torch.Tensor:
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
        return _scan_(torch.empty_like(x), x, ctx.a)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        return _scan_(torch.empty_like(grad), grad, ctx.a, reverse=True), None


class SpikingVoltage(torch.autograd.Function):
    """Voltage recurrence with threshold and hard reset; returns (spikes, pre-reset voltage).

    Backward follows SLAYER: the reset is ignored, so ``g_v[t] = surrogate(v[t]) g_s[t] +
    a_v g_v[t+1]`` and ``g_u = g_v``. The voltage output is for inspection only (no gradient).
    ``delay=True`` emits the spikes already shifted by lava's 1-step output delay, which saves
    the blocks a full copy forward and backward.
    """

    @staticmethod
    def forward(ctx, u: torch.Tensor, params: CubaParams, delay: bool = False):
        a = 1.0 - params.voltage_decay
        theta = params.spike_threshold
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
        ctx.params, ctx.delay = params, delay
        ctx.save_for_backward(v)
        ctx.mark_non_differentiable(v)
        return spikes, v

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_spikes: torch.Tensor, _grad_voltage: torch.Tensor):
        (v,) = ctx.saved_tensors
        params: CubaParams = ctx.params
        g = surrogate(v, params)
        if ctx.delay:
            g[..., :-1].mul_(grad_spikes[..., 1:])
            g[..., -1] = 0
        else:
            g.mul_(grad_spikes)
        return _scan_(g, g, 1.0 - params.voltage_decay, reverse=True), None, None


class MeanCenter(torch.autograd.Function):
    """``u - mean_c(u)`` over all dims but 1, with the mean's gradient included analytically.

    Autograd would expand and divide a full-size tensor for the mean's gradient and then add it;
    here backward is one pass: ``g - mean_c(g)``. Returns (centred u, per-channel mean).
    """

    @staticmethod
    def forward(ctx, u: torch.Tensor):
        dims = [0, *range(2, u.dim())]
        mu = u.mean(dim=dims)
        ctx.dims = dims
        ctx.mark_non_differentiable(mu)
        return u - mu.view(1, -1, *([1] * (u.dim() - 2))), mu

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor, _grad_mu: torch.Tensor):
        return grad - grad.mean(dim=ctx.dims, keepdim=True)


class CubaLIF(nn.Module):
    """CUBA LIF layer: current integrator -> optional mean-only batch norm -> spiking voltage.

    States start at zero on every call (no persistent state). The norm acts on the current, per
    channel (dim 1), between current and voltage, as in lava-dl.
    """

    momentum = 0.1

    def __init__(
        self,
        params: CubaParams,
        num_channels: int | None = None,
        norm: bool = False,
        mode: str = "float",
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise NotImplementedError(f"neuron mode {mode!r} is not implemented (have {MODES})")
        if norm and num_channels is None:
            raise ValueError("norm=True needs num_channels")
        self.params = params
        self.mode = mode
        self.num_channels = num_channels
        self.norm = bool(norm)
        if self.norm:
            self.register_buffer("running_mean", torch.zeros(int(num_channels)))

    def extra_repr(self) -> str:
        return f"{self.params}, num_channels={self.num_channels}, norm={self.norm}, mode={self.mode!r}"

    def current(self, z: torch.Tensor) -> torch.Tensor:
        """Synaptic current; identity (no loop, no copy) when current_decay == 1."""
        a = 1.0 - self.params.current_decay
        if a == 0.0:
            return z
        return LeakyIntegrator.apply(z, a)

    def normalize(self, u: torch.Tensor) -> torch.Tensor:
        """Mean-only batch norm; gradient flows through the batch mean in training."""
        if not self.norm:
            return u
        if u.shape[1] != self.num_channels:
            raise ValueError(f"expected {self.num_channels} channels, got shape {tuple(u.shape)}")
        if self.training:
            centred, mu = MeanCenter.apply(u)
            with torch.no_grad():
                self.running_mean.mul_(1.0 - self.momentum).add_(
                    mu.to(self.running_mean.dtype), alpha=self.momentum
                )
            return centred
        return u - self.running_mean.to(u.dtype).view(1, -1, *([1] * (u.dim() - 2)))

    def dynamics(
        self, z: torch.Tensor, delay: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(normalized current, pre-reset voltage, spikes), for inspection and oracle checks."""
        if z.dim() < 3:
            raise ValueError(f"expected (N, C, ..., T), got shape {tuple(z.shape)}")
        u = self.normalize(self.current(z))
        spikes, voltage = SpikingVoltage.apply(u, self.params, bool(delay))
        return u, voltage, spikes

    def forward(self, z: torch.Tensor, delay: bool = False) -> torch.Tensor:
        """Spikes of z (same shape); ``delay=True`` shifts them one step later (``out[..., 0] = 0``)."""
        return self.dynamics(z, delay)[2]
