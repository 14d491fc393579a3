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

from dataclasses import dataclass, replace

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from . import buffers

#: lava's spike threshold offset (``0.01 / 4096``). Float mode INCLUDES it, so a voltage exactly
#: at ``threshold`` does not spike, as in lava; the surrogate is centred on ``threshold + eps``.
SPIKE_EPS = 0.01 / 4096

#: ``float``: float states, raw weights -- differentiable-friendly, fastest, for training studies.
#: ``exact``: lava-dl 0.6.0's fixed-point CPU numerics bit for bit (integer states in 1/4096,
#: integer decays, 8-bit weights and norm mean) -- for reproducing SLAYER results and for
#: networks meant for Loihi/Lava export. The two differ only by these roundings.
MODES = ("float", "exact")

#: Fixed-point scales of lava-dl's CUBA neuron: states and decays in 1/4096, weights in 1/64.
STATE_SCALE = 4096
WEIGHT_SCALE = 64
#: lava's axonal delay limit (steps).
MAX_DELAY = 62
#: Round-toward-zero right shift by 12 == truncating integer division by this.
_SHIFT = 4096


@dataclass(frozen=True)
class CubaParams:
    """CUBA neuron hyper-parameters in lava-dl conventions (decays are the *lost* fraction).

    ``mode`` picks the numerics (see ``MODES``); every derived constant below already accounts
    for it, so the kernels just read ``retain_current``/``retain_voltage``/``spike_threshold``.
    """

    threshold: float = 1.25
    current_decay: float = 1.0
    voltage_decay: float = 0.3
    tau_grad: float = 0.03
    scale_grad: float = 3.0
    mode: str = "float"

    def __post_init__(self) -> None:
        for name in ("current_decay", "voltage_decay"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0, got {self.threshold}")
        if self.tau_grad <= 0:
            raise ValueError(f"tau_grad must be > 0, got {self.tau_grad}")
        if self.mode not in MODES:
            raise ValueError(f"neuron mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "exact" and int(self.threshold * WEIGHT_SCALE) <= 0:
            raise ValueError(f"threshold {self.threshold} quantizes to 0 in exact mode (step 1/64)")

    @property
    def exact(self) -> bool:
        return self.mode == "exact"

    def layer(self, num_channels: int | None = None, norm: bool = False) -> CubaLIF:
        """One block's neurons (the NeuronParams protocol of snnstudy.model.neuron_models)."""
        return CubaLIF(self, num_channels=num_channels, norm=norm)

    # -- fixed-point constants (exact mode) ---------------------------------------------------
    @property
    def current_decay_int(self) -> int:
        """lava stores ``round(4096 * decay)``; the state keeps ``(4096 - D) / 4096``."""
        return int(round(STATE_SCALE * self.current_decay))

    @property
    def voltage_decay_int(self) -> int:
        return int(round(STATE_SCALE * self.voltage_decay))

    @property
    def threshold_q(self) -> float:
        """Threshold as the neuron uses it: lava truncates it to the 1/64 weight grid."""
        return int(self.threshold * WEIGHT_SCALE) / WEIGHT_SCALE if self.exact else self.threshold

    @property
    def threshold_int(self) -> int:
        """Exact mode spikes iff the integer voltage V (units 1/4096) is ``> threshold_int``:
        ``V / 4096 >= theta + 0.01/4096`` for integer V."""
        return int(self.threshold * WEIGHT_SCALE) * (STATE_SCALE // WEIGHT_SCALE)

    # -- what the kernels use -----------------------------------------------------------------
    @property
    def retain_current(self) -> float:
        """Fraction of the current kept per step; also the backward scan's factor."""
        if self.exact:
            return (STATE_SCALE - self.current_decay_int) / STATE_SCALE
        return 1.0 - self.current_decay

    @property
    def retain_voltage(self) -> float:
        if self.exact:
            return (STATE_SCALE - self.voltage_decay_int) / STATE_SCALE
        return 1.0 - self.voltage_decay

    @property
    def spike_threshold(self) -> float:
        """Comparison level (and surrogate centre): lava's ``theta + eps``."""
        return self.threshold_q + SPIKE_EPS

    @property
    def surrogate_tau(self) -> float:
        """lava scales the surrogate width with the threshold: ``100 * tau_grad * theta``."""
        return 100.0 * self.tau_grad * self.threshold_q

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


def _native_for(x: torch.Tensor):
    """The C kernel library if it can run on x (CPU, float32/64), else None (torch path)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or x.dim() < 2:
        return None
    from . import native

    return native.lib()


def _is_time_major(ut: torch.Tensor) -> bool:
    """Memory is (N, T, M) with the M = prod(shape[2:]) neurons of a step dense in any order
    (channel-first or channels-last), which is all the elementwise-in-neurons kernels need."""
    n, steps = ut.shape[:2]
    m = ut[0, 0].numel() if n and steps else 0
    if (steps > 1 and ut.stride(1) != m) or (n > 1 and ut.stride(0) != steps * m):
        return False
    expected = 1
    for size, stride in sorted(zip(ut.shape[2:], ut.stride()[2:], strict=True), key=lambda p: p[1]):
        if size == 1:
            continue
        if stride != expected:
            return False
        expected *= size
    return True


def time_major(x: torch.Tensor) -> torch.Tensor:
    """(N, ..., T) time-last -> (N, T, ...) with time-major memory: a free view for the blocks'
    tensors (channel-first or channels-last per step), a contiguous copy otherwise."""
    ut = x.movedim(-1, 1)
    return ut if _is_time_major(ut) else ut.contiguous()


def time_last_empty(like_tm: torch.Tensor) -> torch.Tensor:
    """An empty (N, T, ...) buffer with the same (time-major) memory layout as ``like_tm``."""
    return torch.empty_like(like_tm)


def _channels_last_step(ut: torch.Tensor) -> bool:
    """(N, T, C, H, W) whose per-step memory is (H, W, C)."""
    return ut.dim() == 5 and ut.shape[2] > 1 and ut[0, 0].permute(1, 2, 0).is_contiguous() and \
        not ut[0, 0].is_contiguous()


def _dims(x_tm: torch.Tensor) -> tuple[int, int, int]:
    n, steps = x_tm.shape[:2]
    return n, steps, x_tm[0, 0].numel()


def _suffix(x: torch.Tensor) -> str:
    return "f32" if x.dtype == torch.float32 else "f64"


def _native_call(lib, kernel: str, x: torch.Tensor, *args, outputs: int = 1, in_place: bool = False):
    """Runs the C ``<kernel>_f32|f64(x, out_1, .., out_k, n, steps, m, *args, threads)`` on x's time-major
    memory and returns the k outputs time-last. ``in_place``: the one output is x's own memory."""
    xt = time_major(x)
    outs = [xt] if in_place else [time_last_empty(xt) for _ in range(outputs)]
    getattr(lib, f"{kernel}_{_suffix(x)}")(xt.data_ptr(), *(o.data_ptr() for o in outs), *_dims(xt), *args,
                                           torch.get_num_threads())
    return [o.movedim(1, -1) for o in outs]


def native_scan(lib, x: torch.Tensor, a: float, reverse: bool) -> torch.Tensor:
    """``y[t] = a y[t -/+ 1] + x[t]`` over the last axis in one C call; returns time-last."""
    return _native_call(lib, "scan", x, float(a), int(reverse))[0]


class LeakyIntegrator(torch.autograd.Function):
    """Linear recurrence ``y[t] = a y[t-1] + x[t]``; backward is the same scan reversed."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, a: float) -> torch.Tensor:
        ctx.a = float(a)
        lib = _native_for(x)
        if lib is not None:
            return native_scan(lib, x, ctx.a, reverse=False)
        return _scan_(torch.empty_like(x), x, ctx.a)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        lib = _native_for(grad)
        if lib is not None:
            return native_scan(lib, grad, ctx.a, reverse=True), None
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
        a = params.retain_voltage
        theta = params.spike_threshold
        ctx.params, ctx.delay = params, delay
        lib = _native_for(u)
        if lib is not None:
            v, spikes = _native_call(lib, "float_voltage_fwd", u, a, theta, int(delay), outputs=2)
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
        ctx.params, ctx.delay = params, delay
        ctx.save_for_backward(v)
        ctx.mark_non_differentiable(v)
        return spikes, v

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_spikes: torch.Tensor, _grad_voltage: torch.Tensor):
        (v,) = ctx.saved_tensors
        params: CubaParams = ctx.params
        lib = _native_for(v)
        if lib is not None and grad_spikes.dtype == v.dtype:
            # surrogate and product in torch (vectorised exp, threads), then the reverse scan in
            # C in place: scalar libm exp in the kernel cost more than the rest of the backward
            g = surrogate(v, params)
            if ctx.delay:
                g[..., :-1].mul_(grad_spikes[..., 1:])
                g[..., -1] = 0
            else:
                g.mul_(grad_spikes)
            # g has v's time-major memory, so the scan runs on g itself
            return _native_call(lib, "scan", g, float(params.retain_voltage), 1, in_place=True)[0], None, None
        g = surrogate(v, params)
        if ctx.delay:
            g[..., :-1].mul_(grad_spikes[..., 1:])
            g[..., -1] = 0
        else:
            g.mul_(grad_spikes)
        return _scan_(g, g, params.retain_voltage, reverse=True), None, None


# ---------------------------------------------------------------------------------------------
# Exact mode: lava-dl's fixed-point recurrences. States are int64 per step (lava uses int32; the
# wider type only differs where lava would overflow). Every rounding is straight-through in
# backward, which uses the same scans as float mode with the quantized retained fractions.


def _rstz_mul(state: torch.Tensor, keep: int) -> torch.Tensor:
    """``sign(x) * (|x * keep| >> 12)``: truncating division by 4096."""
    return torch.div(state * keep, _SHIFT, rounding_mode="trunc")


def exact_current_forward(
    z: torch.Tensor, params: CubaParams, state: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``U[t] = rstz(U[t-1] (4096 - Dc)) + trunc(4096 z[t])``; returns (U/4096 in z's dtype, U[T-1]).

    ``state`` is the integer U of the step before (None: zero)."""
    keep = STATE_SCALE - params.current_decay_int
    lib = _native_for(z) if state is None else None
    if lib is not None:
        out = _native_call(lib, "exact_current_fwd", z, keep)[0]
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
    u: torch.Tensor, params: CubaParams, state: torch.Tensor | None = None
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


def spikes_from_voltage(v: torch.Tensor, params: CubaParams, delay: bool) -> torch.Tensor:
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
    def forward(ctx, z: torch.Tensor, params: CubaParams) -> torch.Tensor:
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
    def forward(ctx, u: torch.Tensor, params: CubaParams, delay: bool = False):
        ctx.params, ctx.delay = params, delay
        lib = _native_for(u)
        if lib is not None:
            v, spikes = _native_call(lib, "exact_voltage_fwd", u, STATE_SCALE - params.voltage_decay_int,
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


#: lava's 8-bit quantizer (weights and the norm mean): step 2/64, range [-256, 254]/64.
Q8_STEP = 2.0 / WEIGHT_SCALE
Q8_MIN, Q8_MAX = -256.0 / WEIGHT_SCALE, 254.0 / WEIGHT_SCALE


def quantize_8bit(x: torch.Tensor) -> torch.Tensor:
    """``clamp(round(32 x) / 32, -4, 254/64)``: straight-through rounding, zero gradient where
    the rounded value is clamped (torch.round is half-to-even, as in lava)."""
    rounded = x + (torch.round(x / Q8_STEP) * Q8_STEP - x).detach()
    return rounded.clamp(Q8_MIN, Q8_MAX)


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


class QuantMeanCenter(torch.autograd.Function):
    """Exact mode: ``u - q8(mean_c(u))``. The mean's rounding is straight-through, so backward is
    ``g - mean_c(g)`` except in channels whose mean was clamped (there the mean has no gradient).
    Returns (centred u, unquantized per-channel mean, which is what the running mean tracks)."""

    @staticmethod
    def forward(ctx, u: torch.Tensor):
        dims = [0, *range(2, u.dim())]
        mu = u.mean(dim=dims)
        q = torch.round(mu / Q8_STEP) * Q8_STEP
        inside = (q >= Q8_MIN) & (q <= Q8_MAX)
        ctx.dims = dims
        ctx.save_for_backward(inside)
        ctx.mark_non_differentiable(mu)
        return u - q.clamp(Q8_MIN, Q8_MAX).view(1, -1, *([1] * (u.dim() - 2))), mu

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor, _grad_mu: torch.Tensor):
        (inside,) = ctx.saved_tensors
        mean = grad.mean(dim=ctx.dims, keepdim=True)
        return grad - mean * inside.to(grad.dtype).view(1, -1, *([1] * (grad.dim() - 2)))


def _channel_dims(x: torch.Tensor) -> list[int]:
    return [0, *range(2, x.dim())]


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


def saved_once(ctx, name: str, n_fixed: int) -> tuple:
    """The fused kernels' saved tensors: ``n_fixed`` always there, then the dropout mask and the
    pool's inside map, each ``None`` when absent. Their backward writes its gradient into the saved
    voltage in place, so a second backward through the same graph would read garbage: refuse it."""
    if ctx.consumed:
        raise RuntimeError(f"{name}: backward ran twice through the same graph (its saved voltage "
                           "holds the first backward's gradient); retain_graph is not supported here")
    ctx.consumed = True
    fixed, rest = ctx.saved_tensors[:n_fixed], list(ctx.saved_tensors[n_fixed:])
    mk = rest.pop(0) if ctx.has_mask else None
    ins = rest.pop(0) if ctx.has_inside else None
    return (*fixed, mk, ins)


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
    def forward(ctx, u, params: CubaParams, offset, inside, mask, norm_grad: bool, delay: bool, pool, lib,
                consume: bool = False, qcur: bool = False, link: NormLink | None = None,
                channels_first: bool = False):
        ut = time_major(u)
        cl = _channels_last_step(ut)
        if not cl and not ut[0, 0].is_contiguous():
            ut = ut.contiguous()
        n, steps, m = _dims(ut)
        channels = ut.shape[2]
        per_channel = 1 if cl else m // channels  # channel of neuron i: (i // per_channel) % channels
        pk, ph, pw, pscale = 0, 0, 0, 1.0
        if pool is not None:
            pk, pscale = int(pool[0]), float(pool[1])
            ph, pw = ut.shape[-2:]
            if cl:
                st = buffers.empty((n, steps, ph // pk, pw // pk, channels), ut.dtype).permute(0, 1, 4, 2, 3)
            else:
                st = buffers.empty((n, steps, channels, ph // pk, pw // pk), ut.dtype)
        # spikes: the next synapse keeps a uint8 copy, so they die early (not a kept buffer);
        # channels-last neurons may write them channel-first (ocf), what a Flatten reads as is
        ocf = bool(channels_first and cl and pool is None)
        if pool is None and ocf:
            st = torch.empty((n, steps, *ut.shape[2:]), dtype=ut.dtype, device=ut.device)
        elif pool is None:
            st = time_last_empty(ut)
        # a consumed u (the caller's own temporary, saved by no one) holds its voltage in place:
        # the kernel reads each u[t] just before writing v[t] there (one large buffer fewer)
        owns = consume and ut.storage_offset() == 0 and \
            ut.untyped_storage().nbytes() == ut.numel() * ut.element_size()
        vt = ut if owns else buffers.empty_like(ut)
        off = None if offset is None else offset.to(ut.dtype).contiguous()
        mk = None
        if mask is not None:  # in the neurons' memory order
            mk = mask.to(ut.dtype).expand(ut[:, 0].shape)
            mk = (mk.permute(0, 2, 3, 1) if cl else mk).contiguous().view(n, m)
        getattr(lib, f"neuron_fwd_{_suffix(ut)}")(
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
        p: CubaParams = ctx.params
        n, steps, m = _dims(vt)
        pk, ph, pw, pscale = ctx.pool
        g = vt  # in place: each voltage is read once, just before its gradient is written
        sub = None if ctx.link is None else vt.new_empty(ctx.channels)  # deferred to the synapse
        getattr(ctx.lib, f"neuron_bwd_{_suffix(vt)}")(
            vt.data_ptr(), gs.data_ptr(), None if mk is None else mk.data_ptr(), g.data_ptr(), n, steps, m,
            ctx.per_channel, ctx.channels, float(p.retain_voltage), float(p.spike_threshold),
            float(p.surrogate_tau), float(p.surrogate_scale / (2 * p.surrogate_tau)), int(ctx.delay),
            int(ctx.norm_grad), None if ins is None else ins.data_ptr(), pk, ph, pw, pscale, int(ctx.cl),
            None if sub is None else sub.data_ptr(), int(ctx.ocf), torch.get_num_threads())
        if sub is not None:
            ctx.link.grad_offset = sub
        return g.movedim(1, -1), None, None, None, None, None, None, None, None, None, None, None, None


class CubaLIF(nn.Module):
    """CUBA LIF layer: current integrator -> optional mean-only batch norm -> spiking voltage.

    States start at zero on every call (no persistent state; see ``snnstudy.model.stream`` for
    chunked inference). The norm acts on the current, per channel (dim 1), between current and
    voltage, as in lava-dl.

    ``mode`` (default: ``params.mode``) selects float or lava-exact numerics:

    * ``float``: float states, ``v >= theta + eps``, backward factors ``1 - decay``, norm
      subtracts the plain batch mean. Use it for fast training studies.
    * ``exact``: lava-dl 0.6.0 bit for bit: integer states in 1/4096 with truncating shifts,
      decays ``round(4096 d)``, threshold on the 1/64 grid, norm subtracts
      ``q8(mean) = round(32 mean)/32`` (the running mean is kept unquantized, as lava does);
      backward uses the quantized decays. Use it to reproduce SLAYER numbers or for Lava export.
    """

    momentum = 0.1

    def __init__(
        self,
        params: CubaParams,
        num_channels: int | None = None,
        norm: bool = False,
        mode: str | None = None,
    ) -> None:
        super().__init__()
        if mode is not None and mode not in MODES:
            raise NotImplementedError(f"neuron mode {mode!r} is not implemented (have {MODES})")
        if mode is not None and mode != params.mode:
            params = replace(params, mode=mode)
        if norm and num_channels is None:
            raise ValueError("norm=True needs num_channels")
        self.params = params
        self.num_channels = num_channels
        self.norm = bool(norm)
        if self.norm:
            self.register_buffer("running_mean", torch.zeros(int(num_channels)))

    @property
    def mode(self) -> str:
        return self.params.mode

    def extra_repr(self) -> str:
        return f"{self.params}, num_channels={self.num_channels}, norm={self.norm}"

    def current(self, z: torch.Tensor) -> torch.Tensor:
        """Synaptic current. Float mode: identity (no loop, no copy) when current_decay == 1."""
        if self.params.exact:
            return ExactCurrent.apply(z, self.params)
        a = self.params.retain_current
        if a == 0.0:
            return z
        return LeakyIntegrator.apply(z, a)

    def norm_offset(self) -> torch.Tensor:
        """What eval mode subtracts per channel: the running mean (exact mode: ``q8`` of it)."""
        if self.params.exact:
            return quantize_8bit(self.running_mean)
        return self.running_mean

    def normalize(self, u: torch.Tensor) -> torch.Tensor:
        """Mean-only batch norm; gradient flows through the batch mean in training."""
        if not self.norm:
            return u
        if u.shape[1] != self.num_channels:
            raise ValueError(f"expected {self.num_channels} channels, got shape {tuple(u.shape)}")
        if self.training:
            centred, mu = (QuantMeanCenter if self.params.exact else MeanCenter).apply(u)
            with torch.no_grad():
                self.running_mean.mul_(1.0 - self.momentum).add_(
                    mu.to(self.running_mean.dtype), alpha=self.momentum
                )
            return centred
        return u - self.norm_offset().to(u.dtype).view(1, -1, *([1] * (u.dim() - 2)))

    def dynamics(
        self, z: torch.Tensor, delay: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(normalized current, pre-reset voltage, spikes), for inspection and oracle checks."""
        if z.dim() < 3:
            raise ValueError(f"expected (N, C, ..., T), got shape {tuple(z.shape)}")
        u = self.normalize(self.current(z))
        voltage_fn = ExactSpikingVoltage if self.params.exact else SpikingVoltage
        spikes, voltage = voltage_fn.apply(u, self.params, bool(delay))
        return u, voltage, spikes

    def fusable(self, z: torch.Tensor, pool_kernel: int = 0) -> bool:
        """Whether ``forward`` runs the fused C kernels on z (with a following k x k sum pool)."""
        if _native_for(z) is None or z.dim() < 3:
            return False
        return not pool_kernel or (z.dim() == 5 and z.shape[2] >= pool_kernel and z.shape[3] >= pool_kernel)

    def forward(self, z: torch.Tensor, delay: bool = False, mask: torch.Tensor | None = None,
                pool: tuple[int, float] | None = None, consume: bool = False,
                link: NormLink | None = None, channels_first: bool = False) -> torch.Tensor:
        """Spikes of z (same shape); ``delay=True`` shifts them one step later (``out[..., 0] = 0``).

        ``mask``: an already scaled dropout mask of shape ``z.shape[:-1]``, multiplied into the
        spikes. ``pool=(k, scale)``: return ``scale`` times the k x k sums of the spikes instead
        (N, C, H/k, W/k, T), what a following sum-pool synapse computes; needs ``fusable(z, k)``.
        ``consume=True``: z is the caller's temporary, used by nothing else; the fused kernel may
        then overwrite it (it holds the voltage saved for backward). ``link``: the zero-skipping
        conv synapse that made z (see ``NormLink``; used with ``consume`` only).
        ``channels_first``: a layout hint (same values): spikes of channels-last neurons are
        written channel-first per step, which a following Flatten reads without a copy.
        With the C kernels the norm, voltage, dropout, delay (and pool) run fused (one pass
        forward, one backward, only the voltage saved), exact mode's current too where its decay
        is 1; otherwise as ``dynamics``."""
        if z.dim() < 3:
            raise ValueError(f"expected (N, C, ..., T), got shape {tuple(z.shape)}")
        lib = _native_for(z)
        if pool is not None and not self.fusable(z, pool[0]):
            raise ValueError("pool fusion needs the C kernels and H, W of at least the pool kernel")
        if lib is None:
            spikes = self.dynamics(z, delay)[2]
            return spikes if mask is None else spikes * mask.to(spikes.dtype).unsqueeze(-1)
        p = self.params
        identity = self.identity_current
        if link is not None and not (consume and identity and link.channel_sum is not None
                                     and link.quantized == p.exact):
            link = None
        qcur = p.exact and identity and (not (self.norm and self.training) or link is not None)
        u = z if qcur else self.current(z)
        if self.norm and u.shape[1] != self.num_channels:
            raise ValueError(f"expected {self.num_channels} channels, got shape {tuple(u.shape)}")
        mu = None
        if self.norm and self.training:
            with torch.no_grad():
                mu = (link.channel_sum / link.count).to(u.dtype) if link is not None else \
                    u.detach().mean(dim=_channel_dims(u))
        offset, inside, norm_grad = self.norm_terms(mu, u.dtype)
        return FusedNeuron.apply(u, self.params, offset, inside, mask, norm_grad, bool(delay), pool, lib,
                                 bool(consume), qcur, link, bool(channels_first))

    @property
    def identity_current(self) -> bool:
        """The current is z itself (float) or lava's trunc(4096 z) / 4096 (exact): a current decay
        of 1, so the fused kernels need no current pass of their own."""
        p = self.params
        return p.current_decay_int == STATE_SCALE if p.exact else p.retain_current == 0.0

    def norm_terms(self, mu: torch.Tensor | None, dtype: torch.dtype):
        """(offset, inside, norm_grad) of the fused kernels: no norm: (None, None, False); eval:
        the running mean's offset; training: from the batch mean ``mu`` of the current (exact:
        ``clamp(q8(mu))``, gradient where not clamped, as QuantMeanCenter), updating the running
        mean."""
        if not self.norm:
            return None, None, False
        if not self.training:
            return self.norm_offset().detach().to(dtype), None, False
        inside = None
        with torch.no_grad():
            if self.params.exact:
                q = torch.round(mu / Q8_STEP) * Q8_STEP
                inside = (q >= Q8_MIN) & (q <= Q8_MAX)
                offset = q.clamp(Q8_MIN, Q8_MAX)
            else:
                offset = mu
            self.running_mean.mul_(1.0 - self.momentum).add_(mu.to(self.running_mean.dtype), alpha=self.momentum)
        return offset, inside, True
