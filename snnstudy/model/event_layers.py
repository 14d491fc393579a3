"""The event engine's view of an SCNN (see ``snnstudy.model.event``): its spiking blocks as
integer layers (lava-exact parameters, 8-bit weights in 1/32 units, norm offsets as biases), the
tables the C kernel reads (input decoding, weights in its layout, whether int16 accumulators
suffice) and the pure-torch fallback's fan-out tables and scatter."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import nn

from .blocks import Conv, Dense, Flatten, Pool, quantize_8bit
from .neuron import STATE_SCALE, WEIGHT_SCALE, CubaParams


@dataclass
class _Layer:
    kind: str
    in_shape: tuple[int, int, int]  # (C, H, W) of the input ids
    out_shape: tuple[int, int, int]  # (C, H, W); dense: (out, 1, 1)
    k: int
    pad: int
    params: CubaParams
    weight: torch.Tensor  # int32, C layout: pool (1,), conv (in_c, k, k, out_c), dense (in, out)
    bias: torch.Tensor  # int32 (out_c,), 1/4096 units
    in_cf: bool  # input ids channel-first (c*H*W + pix) rather than channel-last (pix*C + c)

    @property
    def n_out(self) -> int:
        c, h, w = self.out_shape
        return c * h * w

    @property
    def n_in(self) -> int:
        c, h, w = self.in_shape
        return c * h * w

    @property
    def keep_c(self) -> int:
        return STATE_SCALE - self.params.current_decay_int

    @property
    def keep_v(self) -> int:
        return STATE_SCALE - self.params.voltage_decay_int

    @property
    def theta(self) -> int:
        return self.params.threshold_int

    @property
    def ahead(self) -> bool:
        """Whether the C kernel runs this layer for all steps before the others (its
        ``snn_event_layer0_ahead``): a sum pool on the raw input whose k*k counts fit uint16."""
        return self.kind == "pool" and self.in_cf and self.k * self.k * 255 <= 65535

    def cost(self, in_rate: float, isa: str = "avx512") -> float:
        """Rough work per step, proportional to the C kernel's time at vector level ``isa`` (fitted
        to its timings; the baseline level taken as avx2), to balance the pipeline stages: every
        neuron's update, and the scatter of input spikes at rate ``in_rate`` (a conv spike adds k
        tap rows of int16 vectors, a pool spike one value, a dense spike its row, summed in
        registers). A layer run ahead costs nothing per step."""
        if self.ahead:
            return 0.0
        neuron, pool, conv_vector, dense_vector, lanes16, lanes32 = _STEP_CYCLES.get(isa, _STEP_CYCLES["avx2"])
        oc = self.out_shape[0]
        per_spike = {"pool": pool, "conv": conv_vector * self.k * math.ceil(self.k * oc / lanes16),
                     "dense": dense_vector * math.ceil(oc / lanes32)}[self.kind]
        return neuron * self.n_out + in_rate * self.n_in * per_spike


#: The C kernel's time by vector level: per neuron update, per pool input spike, per vector of a
#: conv tap row, per vector of a dense row; then the lanes of its int16 and int32 vectors. avx2:
#: CPU cycles, timed per layer on a 2 s sample of the bench's network (AMD EPYC, Zen 2); avx512:
#: 512-bit vector operations, as first fitted on an Intel Xeon (only the ratios matter).
_STEP_CYCLES = {"avx2": (0.82, 3.4, 1.8, 0.7, 16, 8), "avx512": (0.2, 1.0, 1.0, 0.45, 32, 32)}


def _q32(w: torch.Tensor) -> torch.Tensor:
    """lava's 8-bit weight in 1/32 units (int32)."""
    return torch.round(quantize_8bit(w.detach().double()) * (WEIGHT_SCALE // 2)).to(torch.int32)


def _bias(block) -> torch.Tensor:
    n = block.neuron
    if not n.norm:
        return None
    offset = quantize_8bit(n.running_mean.detach().double())
    return torch.round(offset * STATE_SCALE).to(torch.int32)


def _layers_of(net: nn.Module) -> list[_Layer]:
    """The spiking blocks of an SCNN (``features`` then ``head``) as event-engine layers."""
    blocks = [*net.features.children(), *net.head.children()]
    c, h, w = net.in_shape
    layers: list[_Layer] = []
    flat_from: tuple[int, int, int] | None = None  # (C, H, W) before a Flatten
    for block in blocks:
        if isinstance(block, Flatten):
            flat_from = (c, h, w)
            c, h, w = c * h * w, 1, 1
            continue
        if getattr(block, "delay", None) is not None:
            raise NotImplementedError("the event engine does not support axonal delays")
        params = replace(block.neuron.params, mode="exact")
        in_shape, in_cf = (c, h, w), not layers
        if isinstance(block, Pool):
            k = block.kernel
            out = (c, h // k, w // k)
            weight = torch.tensor([round(float(quantize_8bit(torch.tensor(block.weight_scale, dtype=torch.float64)))
                                         * WEIGHT_SCALE // 2)], dtype=torch.int32)
            layer = _Layer("pool", in_shape, out, k, 0, params, weight, torch.zeros(c, dtype=torch.int32), in_cf)
        elif isinstance(block, Conv):
            k, pad = block.kernel, block.padding
            out = (block.out_channels, h + 2 * pad - k + 1, w + 2 * pad - k + 1)
            weight = _q32(block.weight).permute(1, 2, 3, 0).contiguous()  # (in, kh, kw, out)
            layer = _Layer("conv", in_shape, out, k, pad, params, weight, None, in_cf)
        elif isinstance(block, Dense):
            wq = _q32(block.weight)  # (out, in) with in in the model's C, H, W order
            if flat_from is not None and layers:
                fc, fh, fw = flat_from  # ids of a conv/pool layer are channel-last
                wq = wq.view(-1, fc, fh, fw).permute(0, 2, 3, 1).reshape(wq.shape[0], -1)
            weight = wq.t().contiguous()
            layer = _Layer("dense", (block.in_features, 1, 1), (block.out_features, 1, 1), 1, 0, params,
                           weight, None, True)
            flat_from = None
        else:
            raise TypeError(f"unsupported block {type(block).__name__}")
        if layer.bias is None:
            bias = _bias(block)
            layer.bias = torch.zeros(layer.out_shape[0], dtype=torch.int32) if bias is None else bias
        layers.append(layer)
        c, h, w = layer.out_shape
    if not layers or layers[-1].kind != "dense":
        raise ValueError("the event engine expects a network ending in a dense layer")
    return layers


def _decode(layer: _Layer) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(channel, row, column) of every input id of a pool/conv layer."""
    ic, ih, iw = layer.in_shape
    ids = torch.arange(layer.n_in)
    if layer.in_cf:
        ci, pix = ids // (ih * iw), ids % (ih * iw)
    else:
        ci, pix = ids % ic, ids // ic
    return ci, pix // iw, pix % iw


def _input_map(layer: _Layer) -> torch.Tensor | None:
    """The C kernel's input decoding table. Pool: the target neuron or -1. Conv: the taps of each
    input as (acc offset, weight offset) of its first tap row, the number of rows, the row length
    (the k*oc elements of a row are contiguous in both once the kernel columns are reversed)."""
    if layer.kind == "dense":
        return None
    if layer.kind == "pool":
        idx = _fan_table(layer)[0][:, 0]
        return torch.where(idx == layer.n_out, -1, idx).to(torch.int32).contiguous()
    ci, y, x = _decode(layer)
    k, pad = layer.k, layer.pad
    oc, oh, ow = layer.out_shape
    ky0 = (y + pad - oh + 1).clamp(min=0)
    ky1 = (y + pad).clamp(max=k - 1)
    xs = x + pad - (k - 1)  # output column of the first (reversed) kernel column
    q0 = (-xs).clamp(min=0)
    q1 = (ow - 1 - xs).clamp(max=k - 1)
    rows = (ky1 - ky0 + 1).clamp(min=0)
    length = ((q1 - q0 + 1) * oc).clamp(min=0)
    rows = torch.where(length > 0, rows, 0)
    acc_at = ((y + pad - ky0) * ow + xs + q0) * oc
    w_at = ((ci * k + ky0) * k + q0) * oc
    table = torch.stack([acc_at, w_at, rows, length], 1)
    return torch.where((rows > 0).unsqueeze(1), table, 0).to(torch.int32).contiguous()


def _input_bound(layer: _Layer) -> int:
    """The largest |synaptic input| of one step (1/32 units) when every input spikes once: where
    it fits int16 the C engine accumulates in int16 (half the memory traffic of the scatter)."""
    fan_in = {"pool": layer.k * layer.k, "conv": layer.in_shape[0] * layer.k * layer.k,
              "dense": layer.in_shape[0]}[layer.kind]
    return fan_in * int(layer.weight.abs().max())


def _weights_c(layer: _Layer, narrow: bool) -> torch.Tensor:
    """The C kernel's weights (lava's 8-bit weights are -128..127 in 1/32 units): int8, or int16
    for a conv accumulating in int16 (added without a widening step). Conv (in_c, ky, k-1-kx,
    out_c), columns reversed so one tap row is one contiguous run of outputs; dense (in, out);
    pool: unused (its one weight travels as ``pool_w``)."""
    if layer.kind == "pool":
        return torch.zeros(1, dtype=torch.int8)
    w = layer.weight.flip(2) if layer.kind == "conv" else layer.weight
    if int(w.min()) < -128 or int(w.max()) > 127:
        raise ValueError(f"{layer.kind} weights outside lava's 8-bit range")
    return w.to(torch.int16 if narrow and layer.kind == "conv" else torch.int8).contiguous()


def _fan_table(layer: _Layer) -> tuple[torch.Tensor, torch.Tensor]:
    """For every input id: the flat output ids it feeds (``n_out`` = nowhere) and the weights."""
    ic, ih, iw = layer.in_shape
    oc, oh, ow = layer.out_shape
    if layer.kind == "dense":
        return torch.arange(oc).expand(layer.n_in, oc), layer.weight.to(torch.int64)
    ci, y, x = _decode(layer)
    if layer.kind == "pool":
        oy, ox = y // layer.k, x // layer.k
        ok = (oy < oh) & (ox < ow)
        idx = torch.where(ok, (oy * ow + ox) * oc + ci, layer.n_out).unsqueeze(1)
        return idx, torch.full_like(idx, int(layer.weight[0]))
    k = layer.k
    ky = torch.arange(k).view(1, k, 1, 1)
    kx = torch.arange(k).view(1, 1, k, 1)
    o = torch.arange(oc).view(1, 1, 1, oc)
    oy = y.view(-1, 1, 1, 1) + layer.pad - ky
    ox = x.view(-1, 1, 1, 1) + layer.pad - kx
    ok = (oy >= 0) & (oy < oh) & (ox >= 0) & (ox < ow)
    idx = torch.where(ok, (oy * ow + ox) * oc + o, layer.n_out)
    w = layer.weight.to(torch.int64)[ci]  # (n_in, k, k, oc)
    return idx.reshape(layer.n_in, -1), w.reshape(layer.n_in, -1)


def _scatter_torch(layer: _Layer, table, inp: torch.Tensor, n: int) -> torch.Tensor:
    """Synaptic input (n, n_out) in 1/32 units from the active entries of ``inp`` (n, n_in)."""
    idx, w = table
    b, i = inp.nonzero(as_tuple=True)
    acc = torch.zeros(n * (layer.n_out + 1), dtype=torch.int64)
    if b.numel():
        mult = inp[b, i].to(torch.int64).unsqueeze(1)
        acc.index_add_(0, (idx[i] + (b * (layer.n_out + 1)).unsqueeze(1)).flatten(), (w[i] * mult).flatten())
    return acc.view(n, layer.n_out + 1)[:, : layer.n_out]
