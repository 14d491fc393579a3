"""Lava netx HDF5 (``.net``) export of an SCNN, and re-import into snnstudy.

The layout is lava-dl 0.6.0's ``block.export_hdf5`` (see ``shared/reference/lava_netx_tiny_tree.txt``):
``layer/0..n-1``, one group per block, each with ``type`` (``|S10``, shape (1,)) and ``shape``
(int64, torch order [C, H, W] or [N]):

* ``input``: the input shape and a ``neuron/`` group;
* ``pool``: kernelSize/stride/padding/dilation [h, w], ``weight`` (1, 1, k, k) = 64 * weight_scale;
* ``conv``: inChannels, outChannels, groups, kernelSize/stride/padding/dilation, ``weight``
  (out, in, kh, kw) = 64 * q8(w);
* ``flatten``: the flattened shape [C*H*W, 1, 1];
* ``dense``: inFeatures, outFeatures, ``weight`` (out, in) = 64 * q8(w);
* where the block has a norm: ``bias`` = -64 * q8(running_mean) (the norm's mean as a bias);
  where it has an axonal delay: ``delay`` = floor(delay);
* ``neuron/``: type ``CUBA`` (variable-length string), iDecay = round(4096 current_decay),
  vDecay = round(4096 voltage_decay), vThMant = int(64 threshold), refDelay 1, gradedSpike False.

The weights are lava's fixed-point ones, so the file describes the network in exact mode: a
float-mode model is exported as its exact-mode twin. ``load`` rebuilds an exact-mode network
(``NetxNetwork``) whose spikes equal those of ``as_exact(model)`` -- the round trip is checked
by the tests. Lava's own netx reader (lava-nc 0.10) loads input/conv/flatten/dense but not pool.

For a trained run: ``snnstudy.model.netx.export(model, run_dir / "model.net")`` and log that file as
an artifact; ``exportable(model)`` says whether the model has a netx form (the fusion network,
with its two input streams, has none).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import NoReturn

import h5py
import numpy as np
import torch
from torch import nn

from .blocks import Conv, Dense, Flatten, Pool, quantize_8bit, to_time_major
from .neuron import MAX_DELAY, STATE_SCALE, WEIGHT_SCALE, CubaParams
from .neuron_models import cuba_only

NEURON_TYPE = "CUBA"


def exportable(model: nn.Module) -> bool:
    """True for single-stream networks of CUBA neurons (an ``SCNN`` or a loaded ``NetxNetwork``)."""
    return all(hasattr(model, a) for a in ("features", "head", "in_shape")) and cuba_only(model)


def _blocks(model: nn.Module) -> list[nn.Module]:
    if not exportable(model):
        raise TypeError(f"{type(model).__name__} has no netx form (need features, head and in_shape)")
    return [*model.features.children(), *model.head.children()]


def _scalar(group: h5py.Group, name: str, value) -> None:
    group.create_dataset(name, data=np.int64(value))


def _pair(group: h5py.Group, name: str, value: int) -> None:
    group.create_dataset(name, data=np.array([value, value], dtype=np.int64))


def _neuron(group: h5py.Group, params: CubaParams) -> None:
    exact = replace(params, mode="exact")
    g = group.create_group("neuron")
    g.create_dataset("gradedSpike", data=np.bool_(False))
    _scalar(g, "iDecay", exact.current_decay_int)
    _scalar(g, "refDelay", 1)
    g.create_dataset("type", data=NEURON_TYPE, dtype=h5py.string_dtype("utf-8"))
    _scalar(g, "vDecay", exact.voltage_decay_int)
    _scalar(g, "vThMant", int(params.threshold * WEIGHT_SCALE))


def _type(group: h5py.Group, name: str) -> None:
    group.create_dataset("type", data=np.array([name.encode()], dtype="S10"))


def _shape(group: h5py.Group, shape) -> None:
    group.create_dataset("shape", data=np.array(list(shape), dtype=np.int64))


def _weight(w: torch.Tensor) -> np.ndarray:
    return (quantize_8bit(w.detach().double()) * WEIGHT_SCALE).to(torch.float32).cpu().numpy()


def _norm_and_delay(group: h5py.Group, block) -> None:
    neuron = block.neuron
    if neuron.norm:
        bias = -quantize_8bit(neuron.running_mean.detach().double()) * WEIGHT_SCALE
        group.create_dataset("bias", data=bias.to(torch.float32).cpu().numpy())
    if block.delay is not None:
        group.create_dataset("delay", data=block.delay.integer_delay().to(torch.float32).cpu().numpy())


def export(model: nn.Module, path: str | Path) -> Path:
    """Write ``model`` (an SCNN; weights and norm statistics as they are now) as a netx ``.net``."""
    blocks = _blocks(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    c, h, w = (int(v) for v in model.in_shape)
    params = model.params
    with h5py.File(path, "w") as f:
        layers = f.create_group("layer")
        g = layers.create_group("0")
        _neuron(g, params)
        _shape(g, (c, h, w))
        _type(g, "input")
        for i, block in enumerate(blocks, start=1):
            g = layers.create_group(str(i))
            if isinstance(block, Flatten):
                c, h, w = c * h * w, 1, 1
                _shape(g, (c, h, w))
                _type(g, "flatten")
                continue
            if isinstance(block, Pool):
                k = block.kernel
                c, h, w = c, h // k, w // k
                _pair(g, "dilation", 1)
                _pair(g, "kernelSize", k)
                _pair(g, "padding", 0)
                _pair(g, "stride", k)
                weight = np.full((1, 1, k, k), WEIGHT_SCALE * block.pool_weight(), dtype=np.float32)
                kind = "pool"
            elif isinstance(block, Conv):
                k, pad = block.kernel, block.padding
                c, h, w = block.out_channels, h + 2 * pad - k + 1, w + 2 * pad - k + 1
                _pair(g, "dilation", 1)
                _scalar(g, "groups", 1)
                _scalar(g, "inChannels", block.in_channels)
                _pair(g, "kernelSize", k)
                _scalar(g, "outChannels", block.out_channels)
                _pair(g, "padding", pad)
                _pair(g, "stride", 1)
                weight = _weight(block.weight)
                kind = "conv"
            elif isinstance(block, Dense):
                _scalar(g, "inFeatures", block.in_features)
                _scalar(g, "outFeatures", block.out_features)
                c, h, w = block.out_features, None, None
                weight = _weight(block.weight)
                kind = "dense"
            else:
                raise TypeError(f"cannot export block {type(block).__name__}")
            _norm_and_delay(g, block)
            _neuron(g, block.neuron.params)
            _shape(g, (c,) if kind == "dense" else (c, h, w))
            _type(g, kind)
            g.create_dataset("weight", data=weight)
    return path


# ---------------------------------------------------------------------------------------------


class NetxNetwork(nn.Module):
    """A network rebuilt from a ``.net`` file: ``features`` (blocks up to the last flatten, or
    none), ``head`` (the rest); exact mode; input (N, C, H, W, T) or (N, C, T) -> spikes."""

    def __init__(self, in_shape: tuple[int, ...], features: nn.Sequential, head: nn.Sequential,
                 params: CubaParams) -> None:
        super().__init__()
        self.in_shape = tuple(in_shape)
        self.features = features
        self.head = head
        self.params = params
        last = head[-1] if len(head) else features[-1]
        self.n_classes = int(getattr(last, "out_features", 0) or 0)

    def _dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[1:-1]) != self.in_shape:
            raise ValueError(f"expected input (N, {self.in_shape}, T), got {tuple(x.shape)}")
        return self.head(self.features(to_time_major(x, self._dtype())))


#: Bounds on the integers a ``.net`` file declares (sizes, counts, the threshold mantissa).
MAX_SIZE = 2**31 - 1


class _Reader:
    """Typed reads of one ``.net`` file: every value checked for presence, dtype, shape and range
    before it is used, each failure one ValueError naming the file and the HDF5 key."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, key: str, what: str) -> NoReturn:
        raise ValueError(f"{self.path}: {key} {what}")

    def entry(self, g: h5py.Group, name: str, kind=h5py.Dataset):
        """``g[name]``, a dataset (or group) of this file: a link to elsewhere is not followed."""
        key = f"{g.name.rstrip('/')}/{name}"
        link = g.get(name, getlink=True)
        if link is None:
            self.fail(key, "is missing")
        if not isinstance(link, h5py.HardLink) or not isinstance(g[name], kind):
            self.fail(key, f"must be an HDF5 {kind.__name__.lower()} stored in the file")
        return g[name]

    def ints(self, g: h5py.Group, name: str, n: int | tuple[int, ...] = 0, lo: int = 0,
             hi: int = MAX_SIZE) -> tuple[int, ...]:
        """``n`` integers in [lo, hi] (n = 0: one, as a scalar or a (1,) array; a tuple: any of those counts)."""
        ds = self.entry(g, name)
        counts = n if isinstance(n, tuple) else (n,)
        shapes = [((), (1,)) if c == 0 else ((c,),) for c in counts]
        if ds.dtype.kind not in "iu" or not any(ds.shape in s for s in shapes):
            want = " or ".join("an integer" if c == 0 else f"{c} integer{'s' * (c > 1)}" for c in counts)
            self.fail(ds.name, f"must be {want}, got {ds.dtype} {ds.shape}")
        values = tuple(int(v) for v in np.atleast_1d(ds[()]))
        if not all(lo <= v <= hi for v in values):
            self.fail(ds.name, f"must be in [{lo}, {hi}], got {list(values)}")
        return values

    def int(self, g: h5py.Group, name: str, lo: int = 0, hi: int = MAX_SIZE) -> int:
        return self.ints(g, name, 0, lo, hi)[0]

    def text(self, g: h5py.Group, name: str) -> str:
        ds = self.entry(g, name)
        if ds.dtype.kind not in "OS" or ds.shape not in ((), (1,)):
            self.fail(ds.name, f"must be a string, got {ds.dtype} {ds.shape}")
        value = np.atleast_1d(ds[()])[0]
        if not isinstance(value, bytes | str):
            self.fail(ds.name, f"must be a string, got {type(value).__name__}")
        try:
            return value.decode() if isinstance(value, bytes) else value
        except UnicodeDecodeError:
            self.fail(ds.name, "is not UTF-8 text")

    def floats(self, g: h5py.Group, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A finite real array of ``shape`` (trailing axes of size 1 allowed, as lava-dl may write)."""
        ds = self.entry(g, name)
        got = tuple(ds.shape)
        if ds.dtype.kind not in "iuf" or got[: len(shape)] != shape or any(d != 1 for d in got[len(shape):]):
            self.fail(ds.name, f"must be a real array of shape {shape}, got {ds.dtype} {got}")
        values = np.asarray(ds[()], dtype=np.float64).reshape(shape)
        if not (np.abs(values) <= np.finfo(np.float32).max).all():  # the network is float32
            self.fail(ds.name, "holds NaN, infinite or beyond-float32 values")
        return values

    def declared(self, g: h5py.Group, kind: str, want: tuple[int, ...]) -> None:
        """A layer's declared sizes must be its stored weight's (else a few bytes could declare a
        layer of many GB); checked on the shape, before the weight is read."""
        got = tuple(self.entry(g, "weight").shape)
        if got[: len(want)] != want:
            self.fail(g.name, f"declares a {kind} of {want} but its weight is {got}")

    def params(self, g: h5py.Group) -> CubaParams:
        n = self.entry(g, "neuron", h5py.Group)
        kind = self.text(n, "type")
        if kind != NEURON_TYPE:
            self.fail(f"{n.name}/type", f"must be {NEURON_TYPE!r} (only CUBA neurons are supported), got {kind!r}")
        if "gradedSpike" in n:
            ds = self.entry(n, "gradedSpike")
            if ds.dtype.kind not in "biu" or ds.shape not in ((), (1,)) or bool(np.atleast_1d(ds[()])[0]):
                self.fail(ds.name, "must be false (graded spikes are not supported)")
        if "refDelay" in n:
            self.int(n, "refDelay", 1, 1)
        return CubaParams(threshold=self.int(n, "vThMant", 1) / WEIGHT_SCALE,
                          current_decay=self.int(n, "iDecay", 0, STATE_SCALE) / STATE_SCALE,
                          voltage_decay=self.int(n, "vDecay", 0, STATE_SCALE) / STATE_SCALE, mode="exact")

    def pair(self, g: h5py.Group, name: str, lo: int = 0, hi: int = MAX_SIZE) -> int:
        """One value for both axes of an [h, w] pair (only square layers are supported)."""
        h, w = self.ints(g, name, 2, lo, hi)
        if h != w:
            self.fail(f"{g.name}/{name}", f"must be the same for both axes (only square layers are supported), "
                                          f"got {[h, w]}")
        return h

    def norm_and_delay(self, block, g: h5py.Group, channels: int) -> None:
        """Norm (running mean from the bias) and axonal delay of a loaded block."""
        if "bias" in g:
            bias = self.floats(g, "bias", (channels,))
            block.neuron.running_mean.copy_(-torch.as_tensor(bias).to(block.neuron.running_mean.dtype) / WEIGHT_SCALE)
        if "delay" in g:
            d = self.floats(g, "delay", (channels,))
            if np.any(d < 0) or np.any(d > MAX_DELAY):
                self.fail(f"{g.name}/delay", f"must be in [0, {MAX_DELAY}] steps, got {d.min()}..{d.max()}")
            from .blocks import AxonalDelay

            block.delay = AxonalDelay(channels)
            block.delay.delay.data.copy_(torch.as_tensor(d, dtype=torch.float32))


#: The most a network file may declare in all (the paper's networks are a few MB).
MAX_FILE_BYTES = 1 * 2**30


def _pool(r: _Reader, g: h5py.Group, shape: tuple[int, ...], params: CubaParams):
    if len(shape) != 3:
        r.fail(g.name, f"is a pool on a flat input {shape}")
    k = r.pair(g, "kernelSize", 1)
    if r.pair(g, "stride", 1) != k or r.pair(g, "padding") != 0 or r.pair(g, "dilation", 1) != 1:
        r.fail(g.name, "must be a stride = kernel pool without padding or dilation (the only kind supported)")
    c, h, w = shape
    if "bias" in g:
        r.fail(f"{g.name}/bias", "is not allowed: a pool's neuron has no norm")
    if k > min(h, w):
        r.fail(f"{g.name}/kernelSize", f"{k} leaves no map of the {h}x{w} input")
    weight = r.floats(g, "weight", (1, 1, k, k)) / WEIGHT_SCALE
    if np.any(weight != weight.flat[0]):
        r.fail(f"{g.name}/weight", "must be uniform (a sum pool)")
    return Pool(k, params, weight_scale=float(weight.flat[0])), (c, h // k, w // k)


def _conv(r: _Reader, g: h5py.Group, shape: tuple[int, ...], params: CubaParams):
    if len(shape) != 3:
        r.fail(g.name, f"is a conv on a flat input {shape}")
    c, h, w = shape
    in_ch, out_ch = r.int(g, "inChannels", 1), r.int(g, "outChannels", 1)
    k = r.pair(g, "kernelSize", 1)
    r.declared(g, "conv", (out_ch, in_ch, k, k))
    if in_ch != c:
        r.fail(f"{g.name}/inChannels", f"is {in_ch} but the layer before gives {c} channels")
    pad = r.pair(g, "padding", 0, k - 1)  # wider padding only adds outputs that see nothing but zeros
    if r.pair(g, "stride", 1) != 1 or r.pair(g, "dilation", 1) != 1 or r.int(g, "groups", 1) != 1:
        r.fail(g.name, "must be a stride-1, undilated, ungrouped conv (the only kind supported)")
    oh, ow = h + 2 * pad - k + 1, w + 2 * pad - k + 1
    if oh < 1 or ow < 1:
        r.fail(f"{g.name}/kernelSize", f"{k} leaves no map of the {h}x{w} input (padding {pad})")
    weight = r.floats(g, "weight", (out_ch, in_ch, k, k))
    block = Conv(in_ch, out_ch, k, params, padding=pad, norm="bias" in g, dropout=0.0)
    block.weight.data.copy_(torch.as_tensor(weight, dtype=torch.float32) / WEIGHT_SCALE)
    return block, (out_ch, oh, ow)


def _dense(r: _Reader, g: h5py.Group, shape: tuple[int, ...], params: CubaParams):
    n_in, n_out = r.int(g, "inFeatures", 1), r.int(g, "outFeatures", 1)
    r.declared(g, "dense", (n_out, n_in))
    if len(shape) != 1:
        r.fail(g.name, f"is a dense layer on an unflattened input {shape}")
    if n_in != shape[0]:
        r.fail(f"{g.name}/inFeatures", f"is {n_in} but the layer before gives {shape[0]}")
    weight = r.floats(g, "weight", (n_out, n_in))
    block = Dense(n_in, n_out, params, norm="bias" in g, dropout=0.0)
    block.weight.data.copy_(torch.as_tensor(weight, dtype=torch.float32) / WEIGHT_SCALE)
    return block, (n_out,)


_LAYERS = {"pool": _pool, "conv": _conv, "dense": _dense}


def _layers(r: _Reader, f: h5py.File) -> tuple[tuple[int, ...], list[tuple[str, nn.Module]], CubaParams]:
    layers = r.entry(f, "layer", h5py.Group)
    names = set(layers.keys())
    gap = next((i for i in range(len(names)) if str(i) not in names), None)
    if gap is not None:
        r.fail(f"/layer/{gap}", f"is missing (the {len(names)} layers must be numbered 0..{len(names) - 1})")
    if len(names) < 2:
        r.fail("/layer", "must hold the input and at least one layer")
    groups = [r.entry(layers, str(i), h5py.Group) for i in range(len(names))]
    if r.text(groups[0], "type") != "input":
        r.fail("/layer/0/type", "must be 'input'")
    in_shape = r.ints(groups[0], "shape", (3, 1), 1)
    r.params(groups[0])  # checked too, though each layer runs its own neurons
    shape, blocks, first_params = in_shape, [], None
    for i, g in enumerate(groups[1:], start=1):
        kind = r.text(g, "type")
        if kind == "flatten":
            blocks.append((f"flatten{i}", Flatten()))
            shape = (int(np.prod(shape, dtype=object)),)
            continue
        if kind not in _LAYERS:
            r.fail(f"{g.name}/type", f"is an unsupported layer type {kind!r} (supported: input, "
                                     f"{', '.join(_LAYERS)}, flatten)")
        params = r.params(g)
        first_params = first_params or params
        block, shape = _LAYERS[kind](r, g, shape, params)
        with torch.no_grad():
            r.norm_and_delay(block, g, shape[0])
        blocks.append((f"{kind}{i}", block))
    if first_params is None:
        r.fail("/layer", "holds no pool, conv or dense layer")
    return in_shape, blocks, first_params


def load(path: str | Path) -> NetxNetwork:
    """Rebuild the network of a netx ``.net`` file (as written by ``export`` or lava-dl) in eval mode.
    The file is untrusted: its datasets are bounded by what it stores, and each layer's values
    (presence, dtype, shape, range, fit to the layer before) are checked before the layer is built."""
    from snnstudy.hdf5 import check_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such netx file")
    r = _Reader(path)
    try:
        check_file(path, MAX_FILE_BYTES)
        with h5py.File(path, "r") as f:
            in_shape, blocks, params = _layers(r, f)
    except OSError as exc:  # not HDF5, truncated, a corrupt chunk
        raise ValueError(f"{path}: not a readable netx file ({type(exc).__name__}: {exc})") from exc
    cut = max((i + 1 for i, (_, b) in enumerate(blocks) if isinstance(b, Flatten)), default=0)
    net = NetxNetwork(in_shape, nn.Sequential(OrderedDict(blocks[:cut])), nn.Sequential(OrderedDict(blocks[cut:])),
                      params)
    return net.eval()
