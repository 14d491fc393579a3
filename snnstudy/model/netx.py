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


def _read(g: h5py.Group, name: str):
    value = g[name][()]
    return value.decode() if isinstance(value, bytes) else value


def _params(g: h5py.Group) -> CubaParams:
    n = g["neuron"]
    if _read(n, "type") != NEURON_TYPE:
        raise ValueError(f"only CUBA neurons are supported, got {_read(n, 'type')!r}")
    return CubaParams(threshold=int(_read(n, "vThMant")) / WEIGHT_SCALE,
                      current_decay=int(_read(n, "iDecay")) / STATE_SCALE,
                      voltage_decay=int(_read(n, "vDecay")) / STATE_SCALE, mode="exact")


def _setup(block, g: h5py.Group, channels: int) -> None:
    """Norm (running mean from the bias) and axonal delay of a loaded block."""
    if "bias" in g:
        block.neuron.running_mean.copy_(-torch.as_tensor(g["bias"][()], dtype=torch.float64)
                                        .to(block.neuron.running_mean.dtype) / WEIGHT_SCALE)
    if "delay" in g:
        d = torch.as_tensor(g["delay"][()], dtype=torch.float32)
        if d.numel() != channels or bool((d < 0).any() | (d > MAX_DELAY).any()):
            raise ValueError(f"bad delay in {g.name}")
        from .blocks import AxonalDelay

        block.delay = AxonalDelay(channels)
        block.delay.delay.data.copy_(d)


#: The most a network file may declare in all (the paper's networks are a few MB).
MAX_FILE_BYTES = 1 * 2**30


def _check_declared(path, g: h5py.Group, kind: str) -> None:
    """A conv's or dense layer's declared sizes are those of its weight (else a few bytes could
    declare a layer of many GB)."""
    shape = tuple(g["weight"].shape) if "weight" in g else None
    if kind == "dense":
        want = (int(_read(g, "outFeatures")), int(_read(g, "inFeatures")))
    elif kind == "conv":
        kh, kw = (int(v) for v in g["kernelSize"][()])
        want = (int(_read(g, "outChannels")), int(_read(g, "inChannels")), kh, kw)
    else:
        return
    if shape is None or tuple(shape[: len(want)]) != want or int(np.prod(shape)) != int(np.prod(want)):
        raise ValueError(f"{path}: {g.name} declares a {kind} of {want} but its weight is {shape}")


def load(path: str | Path) -> NetxNetwork:
    """Rebuild the network of a netx ``.net`` file (as written by ``export`` or lava-dl) in eval mode.
    The file is untrusted: its datasets are bounded by what it stores, and each layer's declared
    sizes must match its weights before the layer is built."""
    from snnstudy.hdf5 import check_file

    check_file(path, MAX_FILE_BYTES)
    with h5py.File(path, "r") as f:
        layers = f["layer"]
        groups = [layers[str(i)] for i in range(len(layers))]
        if not groups or _read(groups[0], "type")[0].decode() != "input":
            raise ValueError(f"{path}: layer/0 must be the input layer")
        in_shape = tuple(int(v) for v in groups[0]["shape"][()])
        shape = in_shape
        blocks: list[tuple[str, nn.Module]] = []
        first_params = None
        for i, g in enumerate(groups[1:], start=1):
            kind = _read(g, "type")[0].decode()
            if kind == "flatten":
                blocks.append((f"flatten{i}", Flatten()))
                shape = (int(np.prod(shape)), 1, 1)
                continue
            params = _params(g)
            first_params = first_params or params
            norm = "bias" in g
            _check_declared(path, g, kind)
            weight = torch.as_tensor(g["weight"][()], dtype=torch.float32) / WEIGHT_SCALE
            if kind == "pool":
                k = int(g["kernelSize"][()][0])
                if list(g["stride"][()]) != [k, k] or any(g["padding"][()]) or list(g["dilation"][()]) != [1, 1]:
                    raise ValueError(f"{g.name}: only stride = kernel, no padding, no dilation pools are supported")
                if bool((weight != weight.flatten()[0]).any()):
                    raise ValueError(f"{g.name}: the pool weight must be uniform")
                block = Pool(k, params, weight_scale=float(weight.flatten()[0]))
                shape = (shape[0], shape[1] // k, shape[2] // k)
            elif kind == "conv":
                kh, kw = (int(v) for v in g["kernelSize"][()])
                ph, pw = (int(v) for v in g["padding"][()])
                if kh != kw or ph != pw or list(g["stride"][()]) != [1, 1] or list(g["dilation"][()]) != [1, 1] \
                        or int(_read(g, "groups")) != 1:
                    raise ValueError(f"{g.name}: only square, stride-1, undilated, ungrouped convs are supported")
                block = Conv(int(_read(g, "inChannels")), int(_read(g, "outChannels")), kh, params, padding=ph,
                             norm=norm, dropout=0.0)
                block.weight.data.copy_(weight)
                shape = (block.out_channels, shape[1] + 2 * ph - kh + 1, shape[2] + 2 * ph - kh + 1)
            elif kind == "dense":
                block = Dense(int(_read(g, "inFeatures")), int(_read(g, "outFeatures")), params, norm=norm,
                              dropout=0.0)
                block.weight.data.copy_(weight)
                shape = (block.out_features,)
            else:
                raise ValueError(f"{g.name}: unsupported layer type {kind!r}")
            with torch.no_grad():
                _setup(block, g, shape[0])
            blocks.append((f"{kind}{i}", block))
        input_params = _params(groups[0])
    cut = max((i + 1 for i, (_, b) in enumerate(blocks) if isinstance(b, Flatten)), default=0)
    net = NetxNetwork(in_shape, nn.Sequential(OrderedDict(blocks[:cut])), nn.Sequential(OrderedDict(blocks[cut:])),
                      first_params or input_params)
    return net.eval()
