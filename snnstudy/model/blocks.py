"""SLAYER-style blocks: synapse -> CUBA neuron -> dropout -> 1-step output delay.

Synapses run once over all N*T frames (time folded into the batch). Folding a time-last tensor
whose memory is time-major is a free view, and unfolding the conv output back to time-last is a
free view too, so after the first layer no block copies its input to reach the synapse.

Float mode uses the raw weights. Exact (lava fixed-point) mode, chosen by ``params.mode``,
quantizes them in ``effective_weight`` in training and eval (``clamp(round(32 w)/32, -4,
254/64)``, straight-through rounding, zero gradient where clamped), and the pool's weight too.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from . import buffers
from .neuron import MAX_DELAY, CubaLIF, NormLink, quantize_8bit
from .ops.common import dtype_suffix
from .ops.conv import SpikeConv, SpikeConvNeuron, frames_layout, tap_sums
from .ops.delay import shift
from .ops.dense import SpikeLinear
from .ops.pool import SumPool


@runtime_checkable
class Neuron(Protocol):
    """What a block asks of its layer of neurons (a CubaLIF, or any registered model's layer).

    ``mode``: ``float``, or ``exact`` (lava-dl's fixed point: the block then quantizes its
    synapse weights as lava does). ``forward`` runs a whole sample, time last: ``delay=True``
    shifts the spikes one step later, ``mask`` (shape ``z.shape[:-1]``) multiplies them, and
    ``pool=(k, scale)`` returns ``scale`` times their k x k sums instead; ``pool`` is only
    passed where ``fusable(z, k)`` said yes. ``consume=True``: z may be overwritten.
    """

    @property
    def mode(self) -> str: ...

    def __call__(self, z: torch.Tensor, delay: bool = False, mask: torch.Tensor | None = None,
                 pool: tuple[int, float] | None = None, consume: bool = False) -> torch.Tensor: ...

    def fusable(self, z: torch.Tensor, pool_kernel: int = 0) -> bool: ...


class NeuronParams(Protocol):
    """A neuron model's parameters, as the blocks get them (``CubaParams``, or what a registered
    model's ``from_config`` returns, see snnstudy.model.neuron_models): each block makes its own
    layer of neurons from them."""

    @property
    def mode(self) -> str: ...

    def layer(self, num_channels: int | None = None, norm: bool = False) -> Neuron: ...


def to_time_major(x: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Same logical (N, C, ..., T) tensor, memory laid out (N, T, C, ...), in one pass.

    Converting uint8/bool input and reordering it share the single copy.
    """
    dims = (0, x.dim() - 1, *range(1, x.dim() - 1))
    inverse = (0, *range(2, x.dim()), 1)
    moved = x.permute(dims)
    if dtype is None:
        dtype = x.dtype if x.is_floating_point() else torch.get_default_dtype()
    return moved.to(dtype=dtype, memory_format=torch.contiguous_format).permute(inverse)


def fold_time(x: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W, T) -> (N*T, C, H, W); a view when x is time-major in memory."""
    n, c, h, w, t = x.shape
    return x.permute(0, 4, 1, 2, 3).reshape(n * t, c, h, w)


def unfold_time(y: torch.Tensor, n: int) -> torch.Tensor:
    """(N*T, C, H, W) -> (N, C, H, W, T) as a view (memory stays time-major)."""
    nt, c, h, w = y.shape
    return y.view(n, nt // n, c, h, w).permute(0, 2, 3, 4, 1)


def delay_shift(s: torch.Tensor) -> torch.Tensor:
    """lava's 1-step output delay: ``out[..., 0] = 0``, ``out[..., t] = s[..., t-1]``."""
    out = torch.empty_like(s)
    out[..., 0] = 0
    out[..., 1:] = s[..., :-1]
    return out


def _as_float(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return x if x.is_floating_point() else x.to(dtype)


class SpikeDropout(nn.Module):
    """Dropout of whole neurons for a whole sample: one mask per (sample, neuron), constant in time.

    ``mask`` (0/1, broadcastable to ``(N, C, [H, W,] 1)``) may be given explicitly, e.g. to replay
    a reference; an explicit mask is applied even in eval mode.
    """

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p must be in [0, 1), got {p}")
        self.p = float(p)

    def extra_repr(self) -> str:
        return f"p={self.p}"

    def scaled_mask(self, s: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor | None:
        """The factor ``forward`` multiplies ``s`` (N, C, ..., T) by, shaped ``s.shape[:-1]``; None
        where dropout is off. Draws the random mask exactly as ``forward`` does."""
        if mask is None:
            if not self.training or self.p == 0.0:
                return None
            mask = torch.empty(s.shape[:-1] + (1,), dtype=s.dtype, device=s.device)
            mask.bernoulli_(1.0 - self.p)
        else:
            mask = mask.to(dtype=s.dtype, device=s.device)
            if mask.dim() == s.dim() - 1:
                mask = mask.unsqueeze(-1)
        return (mask * (1.0 / (1.0 - self.p))).expand(s.shape[:-1] + (1,)).squeeze(-1)

    def forward(self, s: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        scale = self.scaled_mask(s, mask)
        return s if scale is None else s * scale.unsqueeze(-1)


class AxonalDelay(nn.Module):
    """lava's learnable axonal delay: one delay per channel (dim 1), integer part used,
    clamped to ``[0, MAX_DELAY]``. ``out[..., t] = x[..., t - d]`` with zeros before t = d.

    Gradient to x: shifted back. Gradient to the delay: ``-sum_t g[t] (out[t] - out[t-1])``
    (a later arrival moves the train right, the backward difference estimates the slope).
    """

    def __init__(self, channels: int, init: float = 0.0) -> None:
        super().__init__()
        self.delay = nn.Parameter(torch.full((int(channels),), float(init)))

    def integer_delay(self) -> torch.Tensor:
        return self.delay.detach().clamp(0, MAX_DELAY).floor().long()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return shift(x, self.delay, self.integer_delay())


class SpikingBlock(nn.Module):
    """synapse -> neuron -> dropout -> 1-step delay -> optional axonal delay; subclasses define
    ``synapse``. The neurons are whatever model ``params`` describe (``params.layer``); their
    numerics (float or lava-exact) follow ``params.mode``."""

    def __init__(
        self, params: NeuronParams, channels: int, norm: bool, dropout: float, delay: bool = False
    ) -> None:
        super().__init__()
        self.neuron = params.layer(channels, norm)
        self.dropout = SpikeDropout(dropout)
        if delay and channels is None:
            raise ValueError("an axonal delay needs a channel count")
        self.delay = AxonalDelay(channels) if delay else None

    @property
    def exact(self) -> bool:
        return self.neuron.mode == "exact"

    def synapse(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def synapse_linked(self, x: torch.Tensor) -> tuple[torch.Tensor, NormLink | None]:
        """``synapse(x)``, and the NormLink its zero-skipping kernel filled (None: no link)."""
        return self.synapse(x), None

    def forward(self, x: torch.Tensor, drop_mask: torch.Tensor | None = None) -> torch.Tensor:
        z, link = self.synapse_linked(x)
        return self.activate(z, drop_mask, consume=True, link=link)

    def activate(self, z: torch.Tensor, drop_mask: torch.Tensor | None = None, consume: bool = False,
                 link: NormLink | None = None, channels_first: bool = False) -> torch.Tensor:
        """Everything after the synapse: neuron, dropout, delays, for synaptic input z
        (``consume=True``: z is a temporary nothing else uses, which the neuron may overwrite;
        ``link``: what ``synapse_linked`` returned with z; ``channels_first``: a layout hint, the
        spikes are wanted channel-first per step in memory, as a following Flatten reads them
        without a copy)."""
        # The dropout mask is constant in time, so dropout and the 1-step delay commute; the
        # neuron emits already-delayed, already-dropped spikes (same result as
        # delay_shift(dropout(s))) in one fused pass.
        hint = {"channels_first": True} if channels_first and isinstance(self.neuron, CubaLIF) else {}
        out = self.neuron(z, delay=True, mask=self.dropout.scaled_mask(z, drop_mask), consume=consume,
                          **_linked(link, consume), **hint)
        return out if self.delay is None else self.delay(out)

    def can_fuse_pool(self, z: torch.Tensor, pool: Pool) -> bool:
        """Whether ``activate_pooled(z, pool)`` may run (no axonal delay, C kernels, sizes)."""
        return self.delay is None and isinstance(pool, Pool) and self.neuron.fusable(z, pool.kernel)

    def activate_pooled(self, z: torch.Tensor, pool: Pool, drop_mask: torch.Tensor | None = None,
                        consume: bool = False, link: NormLink | None = None) -> torch.Tensor:
        """``pool.synapse(self.activate(z))`` in one fused pass: the spikes are summed into the
        pool's windows as they are produced, so the full-size spike tensor is never stored."""
        mask = self.dropout.scaled_mask(z, drop_mask)
        return self.neuron(z, delay=True, mask=mask, pool=(pool.kernel, pool.pool_weight()), consume=consume,
                           **_linked(link, consume))


def _linked(link: NormLink | None, consume: bool) -> dict:
    """The neuron's ``link`` argument, passed only where there is one (other neuron models take
    none) and only for a consumed z (the link's deferred gradient needs z to have no other use)."""
    return {"link": link} if link is not None and consume else {}


def _init_weight(weight: nn.Parameter, scale: float) -> None:
    """torch's default init (uniform +-1/sqrt(fan_in)) times lava's ``weight_scale``: sparse
    spike inputs leave a network at scale 1 silent, and a silent network learns slowly."""
    nn.init.kaiming_uniform_(weight, a=math.sqrt(5))
    with torch.no_grad():
        weight.mul_(float(scale))


class _WeightedBlock(SpikingBlock):
    def effective_weight(self) -> torch.Tensor:
        """Weight the synapse uses. Float mode: raw. Exact mode: lava's 8-bit ``q8(w)``."""
        return quantize_8bit(self.weight) if self.exact else self.weight


# -- which synapse kernel runs: zero-skipping (snnstudy.model.ops) or torch's dense op ---------
# (module globals read at call time, so that tests can force either path here)

#: Synapses skip zero inputs (C kernels) where at most this fraction of the inputs is non-zero;
#: above it the dense BLAS/oneDNN op is faster (measured on the bench network, 1 and 2 threads).
SPARSE_MAX_RATE = 0.25
#: inputs at least this large are kept as uint8 for backward where they are 0/1 spikes
PACK_MIN_BYTES = 1 << 20


class _Scan:
    """What one pass over a synapse's input found (see spike_stats.c)."""

    def __init__(self, lib, integral: bool, xsum: torch.Tensor | None, packed: torch.Tensor | None) -> None:
        self.lib, self.integral, self.xsum, self.packed = lib, integral, xsum, packed


def _spike_scan(x: torch.Tensor, w: torch.Tensor, frame: int = 0, sums: bool = False) -> _Scan | None:
    """Whether the zero-skipping synapse may run on x (CPU, float32/64, C kernels, at most
    SPARSE_MAX_RATE non-zero): None, or in the same pass over x its frame sums (``sums``, frames
    of ``frame`` values) and, where backward will need x and x is 0/1 spikes, a uint8 copy."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or w.dtype != x.dtype \
            or x.numel() == 0:
        return None
    from . import native

    lib = native.lib()
    if lib is None:
        return None
    flat = x if x.is_contiguous() or x.is_contiguous(memory_format=torch.channels_last) else x.contiguous()
    frame = frame or flat.numel()
    xsum = torch.empty(frame, dtype=torch.float64) if sums else None
    grad = torch.is_grad_enabled() and (x.requires_grad or w.requires_grad)
    packed = torch.empty(flat.numel(), dtype=torch.uint8) \
        if grad and flat.numel() * flat.element_size() >= PACK_MIN_BYTES else None
    flags = torch.zeros(3, dtype=torch.int64)
    getattr(lib, f"spike_stats_{dtype_suffix(x)}")(flat.data_ptr(), flat.numel() // frame, frame,
                                                   None if xsum is None else xsum.data_ptr(),
                                                   None if packed is None else packed.data_ptr(), flags.data_ptr(),
                                                   torch.get_num_threads())
    nonzero, integral, binary = flags.tolist()
    if nonzero > SPARSE_MAX_RATE * x.numel():
        return None
    return _Scan(lib, bool(integral), xsum, packed if binary else None)


def conv_neuron(block: Conv, x: torch.Tensor, pool: Pool | None, drop_mask: torch.Tensor | None = None):
    """``block``'s synapse and neuron (and ``pool``'s synapse after it) as one SpikeConvNeuron
    pass, or None where that does not apply (then run them one by one): a CubaLIF neuron whose
    current is the identity, no axonal delay, C kernels, sparse float input frames; in exact
    mode with the batch norm, integer inputs (so that the batch mean of z follows from them)."""
    neuron = block.neuron
    if not isinstance(neuron, CubaLIF) or block.delay is not None or not neuron.identity_current:
        return None
    w = block.effective_weight()
    xf = _as_float(fold_time(x), w.dtype)
    cl = frames_layout(xf)
    n = x.shape[0]
    f, c, h, wd = xf.shape
    o, k, pad = block.out_channels, block.kernel, block.padding
    ho, wo = h + 2 * pad - k + 1, wd + 2 * pad - k + 1
    if cl is None or (pool is not None and (ho < pool.kernel or wo < pool.kernel)):
        return None
    training_norm = neuron.norm and neuron.training
    scan = _spike_scan(xf, w, frame=c * h * wd, sums=training_norm)
    if scan is None:
        return None
    mu = None
    if training_norm:
        if block.exact and not scan.integral:
            return None  # z may be off the 1/4096 grid: its quantized current's mean needs z itself
        # the frame sums in x's memory order, as (C, H, W)
        xsum = scan.xsum.view(h, wd, c).permute(2, 0, 1) if cl else scan.xsum.view(c, h, wd)
        with torch.no_grad():  # sum_o z = sum over taps of w times the inputs that tap reaches
            taps = tap_sums(xsum, pad, ho, wo)
            mu = ((w.detach().double() * taps.unsqueeze(0)).sum(dim=(1, 2, 3)) / (f * ho * wo)).to(w.dtype)
    offset, inside, norm_grad = neuron.norm_terms(mu, w.dtype)
    shape_like = xf.new_zeros(()).expand(n, o, ho, wo, 1)  # what the dropout mask is drawn for
    mask = block.dropout.scaled_mask(shape_like, drop_mask)
    if mask is not None:
        mask = mask.permute(0, 2, 3, 1).reshape(n, ho * wo * o)  # the neurons' channels-last order
    pool_arg = None if pool is None else (pool.kernel, pool.pool_weight())
    graph = torch.is_grad_enabled() and (xf.requires_grad or w.requires_grad)
    return SpikeConvNeuron.apply(xf, w, neuron.params, pad, cl, n, offset, inside, mask, norm_grad, pool_arg, scan.lib,
                                 scan.packed, graph)


def conv_synapse(x: torch.Tensor, w: torch.Tensor, padding: int, link: NormLink | None = None) -> torch.Tensor:
    """conv2d (stride 1, no bias) of frames x (F, C, H, W): zero-skipping where x is sparse (then
    ``link``, if given, is filled, see NormLink)."""
    cl = frames_layout(x)
    scan = None if cl is None else _spike_scan(x, w)
    if scan is None:
        return F.conv2d(x, w, padding=padding)
    return SpikeConv.apply(x, w, padding, scan.lib, cl, link, scan.packed)


def linear_synapse(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x @ w.T`` over the last axis of x (..., C): zero-skipping where x is sparse."""
    rows = x.reshape(-1, x.shape[-1])
    scan = _spike_scan(rows, w)
    if scan is None:
        return F.linear(x, w)
    if not rows.is_contiguous():
        rows = rows.contiguous()
    return SpikeLinear.apply(rows, w, scan.lib, scan.packed).view(*x.shape[:-1], w.shape[0])


class Pool(SpikingBlock):
    """SUM pool (fixed weight ``weight_scale``), stride = kernel, neuron without norm."""

    def __init__(
        self, kernel: int, params: NeuronParams, weight_scale: float = 1.0, dropout: float = 0.0
    ) -> None:
        super().__init__(params, channels=None, norm=False, dropout=dropout)
        self.kernel = int(kernel)
        self.weight_scale = float(weight_scale)

    def extra_repr(self) -> str:
        return f"kernel={self.kernel}, weight_scale={self.weight_scale}"

    def synapse(self, x: torch.Tensor) -> torch.Tensor:
        xf = _as_float(fold_time(x), torch.get_default_dtype())
        return unfold_time(SumPool.apply(xf, self.kernel, self.pool_weight()), x.shape[0])

    def synapse_raw(self, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """The sum pool straight on a raw (N, C, H, W, T) input in its own layout (e.g. uint8
        spike counts, time-last): the big input is read once, never converted to float or
        reordered; only the k*k times smaller result is. Exact: sums of small integers."""
        n, c, h, w, t = x.shape
        k = self.kernel
        ho, wo = h // k, w // k
        if (x.device.type == "cpu" and x.dtype == torch.uint8 and x.is_contiguous()
                and dtype in (torch.float32, torch.float64)):
            from . import native

            lib = native.lib()
            if lib is not None:  # one C pass, written time-major and channels-last (what the
                # CPU convolutions run fastest on; the layout then carries through the blocks)
                out = buffers.empty((n, t, ho, wo, c), dtype)
                getattr(lib, "input_pool_" + ("f32" if dtype == torch.float32 else "f64"))(
                    x.data_ptr(), out.data_ptr(), n, c, h, w, t, k, self.pool_weight(), 1, torch.get_num_threads())
                return out.permute(0, 4, 2, 3, 1)
        xs = x[:, :, : ho * k, : wo * k].reshape(n, c, ho, k, wo, k, t)
        y = xs.sum(dim=(3, 5), dtype=dtype)
        scale = self.pool_weight()
        return y.mul_(scale) if scale != 1.0 else y

    def pool_weight(self) -> float:
        """The pool's fixed weight; exact mode quantizes it like every lava synapse weight."""
        if self.exact:
            return float(quantize_8bit(torch.tensor(self.weight_scale, dtype=torch.float64)))
        return self.weight_scale


class Conv(_WeightedBlock):
    """2-D conv synapse (no bias, torch default init) on (N, C, H, W, T)."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel: int,
        params: NeuronParams,
        padding: int | None = None,
        norm: bool = True,
        dropout: float = 0.1,
        weight_scale: float = 1.0,
        delay: bool = False,
    ) -> None:
        super().__init__(params, channels=out_ch, norm=norm, dropout=dropout, delay=delay)
        self.in_channels, self.out_channels = int(in_ch), int(out_ch)
        self.kernel = int(kernel)
        self.padding = self.kernel // 2 if padding is None else int(padding)
        self.weight = nn.Parameter(torch.empty(self.out_channels, self.in_channels, self.kernel, self.kernel))
        _init_weight(self.weight, weight_scale)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel={self.kernel}, padding={self.padding}"

    def synapse(self, x: torch.Tensor) -> torch.Tensor:
        return self.synapse_linked(x)[0]

    def synapse_linked(self, x: torch.Tensor) -> tuple[torch.Tensor, NormLink | None]:
        w = self.effective_weight()
        link = NormLink(quantized=self.exact) if isinstance(self.neuron, CubaLIF) and self.neuron.norm else None
        y = conv_synapse(_as_float(fold_time(x), w.dtype), w, self.padding, link)
        return unfold_time(y, x.shape[0]), None if link is None or link.channel_sum is None else link


class Dense(_WeightedBlock):
    """Fully connected synapse (no bias, torch default init) on (N, C, T)."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        params: NeuronParams,
        norm: bool = True,
        dropout: float = 0.1,
        weight_scale: float = 1.0,
        delay: bool = False,
    ) -> None:
        super().__init__(params, channels=out_features, norm=norm, dropout=dropout, delay=delay)
        self.in_features, self.out_features = int(in_features), int(out_features)
        self.weight = nn.Parameter(torch.empty(self.out_features, self.in_features))
        _init_weight(self.weight, weight_scale)

    def extra_repr(self) -> str:
        return f"{self.in_features}, {self.out_features}"

    def synapse(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 3:
            raise ValueError(f"Dense expects (N, C, T), got shape {tuple(x.shape)}")
        w = self.effective_weight()
        # (N, T, C) @ w.T -> (N, T, out); transposing back is a view, memory stays time-major.
        return linear_synapse(_as_float(x, w.dtype).transpose(1, 2), w).transpose(1, 2)


class Flatten(nn.Module):
    """(N, C, H, W, T) -> (N, C*H*W, T) in C, H, W order; no neuron, no delay."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w, t = x.shape
        return x.permute(0, 4, 1, 2, 3).reshape(n, t, c * h * w).transpose(1, 2)
