"""The paper's spiking CNN and the two-stream (event + depth) fusion network."""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping

import torch
from torch import nn

from snnstudy.errors import ConfigError

from .blocks import Conv, Dense, Flatten, NeuronParams, Pool, conv_neuron, to_time_major
from .neuron import CubaParams

#: The feature extractor's layers in order; a pool of 1 is left out.
FEATURE_LAYERS = ("input_pool", "conv1", "pool1", "conv2", "pool2")


def _pool_size(topology: Mapping, key: str) -> int:
    value = topology[key] if key in topology else 1
    k = int(value)
    if k < 1 or k != value:
        raise ConfigError(f"topology.{key}", value, "must be a positive integer")
    return k


def _conv_spec(topology: Mapping, key: str) -> tuple[int, int, int]:
    if key not in topology:
        raise ValueError(f"topology is missing {key!r}")
    spec = topology[key]
    try:
        channels, kernel = int(spec["channels"]), int(spec["kernel"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"topology[{key!r}] needs 'channels' and 'kernel', got {spec!r}") from exc
    padding = spec.get("padding") if hasattr(spec, "get") else None
    padding = kernel // 2 if padding is None else int(padding)  # null: same size
    if channels < 1 or kernel < 1 or not 0 <= padding < kernel:
        raise ValueError(f"topology[{key!r}] has invalid values {spec!r}")
    return channels, kernel, padding


def layer_sizes(in_hw: tuple[int, int], topology: Mapping) -> list[tuple[str, int, int]]:
    """(layer, height, width) after each layer of the feature extractor for an ``in_hw`` input.

    Pure arithmetic, so a config can be checked before any network (or data) exists; a layer
    that leaves no map is a ConfigError naming its topology key."""
    h, w = (int(v) for v in in_hw)
    sizes = []
    for key in FEATURE_LAYERS:
        if key.startswith("conv"):
            _, kernel, padding = _conv_spec(topology, key)
            nh, nw = h + 2 * padding - kernel + 1, w + 2 * padding - kernel + 1
            if nh <= 0 or nw <= 0:
                raise ConfigError(f"topology.{key}.kernel", kernel,
                                  f"leaves a zero-size map ({h}x{w} -> {nh}x{nw}); at most {min(h, w) + 2 * padding}")
        else:
            k = _pool_size(topology, key)
            nh, nw = h // k, w // k
            if nh == 0 or nw == 0:
                raise ConfigError(f"topology.{key}", k, f"leaves a zero-size map ({h}x{w} -> {nh}x{nw}); "
                                                        f"at most {min(h, w)}")
        h, w = nh, nw
        sizes.append((key, h, w))
    return sizes


def _check_time(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    if a.shape[0] != b.shape[0] or a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"{what}: batch and time must match, got shapes {tuple(a.shape)} and {tuple(b.shape)}"
        )


def run_features(features: nn.Sequential, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Apply ``features`` to a raw input. A leading sum pool runs on the sparse input itself
    (no float copy of the full-size input); otherwise the input is converted once, time-major."""
    blocks = list(features.children())
    if blocks and isinstance(blocks[0], Pool) and not x.requires_grad:
        out = blocks[0].activate(blocks[0].synapse_raw(x, dtype), consume=True)
        blocks = blocks[1:]
    else:
        out = to_time_major(x, dtype)
    i = 0
    while i < len(blocks):
        block = blocks[i]
        nxt = blocks[i + 1] if i + 1 < len(blocks) else None
        if isinstance(block, Conv) and isinstance(nxt, Pool) and nxt.delay is None:
            pooled = conv_neuron(block, out, nxt)  # conv, neuron and pool sums in one pass
            if pooled is not None:
                # the conv kept what its backward needs (uint8): its float input goes before the
                # pool's neuron allocates (at b8 T=500 that is the forward's peak)
                out = None
                # before a Flatten the spikes are written channel-first: its reshape is then a view
                flat = i + 2 < len(blocks) and isinstance(blocks[i + 2], Flatten)
                out = nxt.activate(pooled, consume=True, channels_first=flat)
                i += 2
                continue
        if isinstance(block, (Conv, Pool)) and isinstance(nxt, Pool):
            z, link = block.synapse_linked(out)
            if block.can_fuse_pool(z, nxt):
                # this block's spikes go straight into the pool's sums (same values, no full-size
                # spike tensor); then the pool's own neuron
                out = nxt.activate(block.activate_pooled(z, nxt, consume=True, link=link), consume=True)
            else:
                out = nxt(block.activate(z, consume=True, link=link))
            i += 2
            continue
        out = block(out)
        i += 1
    return out


class SCNN(nn.Module):
    """Pool -> Conv -> Pool -> Conv -> Pool -> Flatten (``features``), then Dense -> Dense (``head``).

    Pools of size 1 are left out. Input (N, C, H, W, T), any dtype (spike counts as uint8 are
    converted once, together with the time-major reordering); output spikes (N, n_classes, T).
    """

    def __init__(
        self,
        in_shape: tuple[int, int, int],
        n_classes: int,
        topology: Mapping,
        params: NeuronParams | None = None,
        dropout: float = 0.1,
        norm: bool = True,
    ) -> None:
        super().__init__()
        params = CubaParams() if params is None else params
        c, h, w = (int(v) for v in in_shape)
        self.in_shape = (c, h, w)
        self.n_classes = int(n_classes)
        self.params = params
        layers: OrderedDict[str, nn.Module] = OrderedDict()
        scale = float(topology.get("weight_scale", 1.0))

        sizes = layer_sizes((h, w), topology)
        for key, _, _ in sizes:
            if key.startswith("conv"):
                channels, kernel, padding = _conv_spec(topology, key)
                layers[key] = Conv(c, channels, kernel, params, padding=padding, norm=norm, dropout=dropout,
                                   weight_scale=scale)
                c = channels
            elif _pool_size(topology, key) > 1:
                layers[key] = Pool(_pool_size(topology, key), params)
        _, h, w = sizes[-1]
        layers["flatten"] = Flatten()
        self.features = nn.Sequential(layers)
        self.feature_shape = (c, h, w)
        self.feature_size = c * h * w

        if "dense" not in topology:
            raise ValueError("topology is missing 'dense'")
        hidden = int(topology["dense"])
        self.head = nn.Sequential(
            OrderedDict(
                dense1=Dense(self.feature_size, hidden, params, norm=norm, dropout=dropout, weight_scale=scale),
                dense2=Dense(hidden, self.n_classes, params, norm=norm, dropout=0.0, weight_scale=scale),
            )
        )

    def _dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def extract(self, x: torch.Tensor) -> torch.Tensor:
        """Feature spikes (N, feature_size, T)."""
        if x.dim() != 5 or tuple(x.shape[1:4]) != self.in_shape:
            raise ValueError(f"expected input (N, {self.in_shape}, T), got {tuple(x.shape)}")
        return run_features(self.features, x, self._dtype())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.extract(x))


class FusionSCNN(nn.Module):
    """Two SCNN feature extractors (event, depth) whose spikes are concatenated into a new head.

    The extractors are the very ``features`` modules of the given SCNNs (shared, not copied).
    Frozen extractors also stay in eval mode, so their norm statistics and dropout stay fixed.
    """

    def __init__(
        self,
        event: SCNN,
        depth: SCNN,
        n_classes: int,
        hidden: int = 512,
        params: NeuronParams | None = None,
        dropout: float = 0.1,
        norm: bool = True,
        weight_scale: float = 1.0,
    ) -> None:
        super().__init__()
        params = event.params if params is None else params
        self.params = params
        self.event_in_shape, self.depth_in_shape = event.in_shape, depth.in_shape
        self.event_features = event.features
        self.depth_features = depth.features
        self.event_feature_size, self.depth_feature_size = event.feature_size, depth.feature_size
        self.feature_size = event.feature_size + depth.feature_size
        self.n_classes = int(n_classes)
        self.head = nn.Sequential(
            OrderedDict(
                dense1=Dense(self.feature_size, int(hidden), params, norm=norm, dropout=dropout,
                             weight_scale=weight_scale),
                dense2=Dense(int(hidden), self.n_classes, params, norm=norm, dropout=0.0,
                             weight_scale=weight_scale),
            )
        )
        self._frozen = False

    def _dtype(self) -> torch.dtype:
        return next(self.head.parameters()).dtype

    def forward(self, x_event: torch.Tensor, x_depth: torch.Tensor) -> torch.Tensor:
        for name, x, shape in (
            ("x_event", x_event, self.event_in_shape),
            ("x_depth", x_depth, self.depth_in_shape),
        ):
            if x.dim() != 5 or tuple(x.shape[1:4]) != shape:
                raise ValueError(f"{name}: expected (N, {shape}, T), got {tuple(x.shape)}")
        _check_time(x_event, x_depth, "FusionSCNN inputs")
        fe = run_features(self.event_features, x_event, self._dtype())
        fd = run_features(self.depth_features, x_depth, self._dtype())
        _check_time(fe, fd, "FusionSCNN features")
        # Concatenate the (N, T, F) views so the result stays time-major for the Dense synapse.
        joined = torch.cat([fe.transpose(1, 2), fd.transpose(1, 2)], dim=2).transpose(1, 2)
        return self.head(joined)

    @staticmethod
    def _load(target: nn.Module, state_dict: Mapping[str, torch.Tensor], which: str) -> list:
        prefix = "features."
        source = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
        own = target.state_dict()
        for key, value in own.items():
            if key not in source:
                raise ValueError(
                    f"{which} state_dict is missing key {prefix + key!r} (shape {tuple(value.shape)})"
                )
            if tuple(source[key].shape) != tuple(value.shape):
                raise ValueError(
                    f"{which} state_dict key {prefix + key!r} has shape {tuple(source[key].shape)}, "
                    f"expected {tuple(value.shape)}"
                )
        extra = sorted(set(source) - set(own))
        if extra:
            raise ValueError(f"{which} state_dict has unexpected key {prefix + extra[0]!r}")
        return [(own[k], source[k]) for k in own]

    def load_extractors(
        self, event_state_dict: Mapping[str, torch.Tensor], depth_state_dict: Mapping[str, torch.Tensor]
    ) -> None:
        """Copy ``features.*`` of trained SCNN state_dicts; validates both before copying any."""
        pairs = self._load(self.event_features, event_state_dict, "event")
        pairs += self._load(self.depth_features, depth_state_dict, "depth")
        with torch.no_grad():
            for dst, src in pairs:
                dst.copy_(src)

    def freeze_extractors(self, flag: bool = True) -> None:
        """Stop (or restart) training the extractors; frozen ones are kept in eval mode."""
        self._frozen = bool(flag)
        for module in (self.event_features, self.depth_features):
            module.requires_grad_(not self._frozen)
        self.train(self.training)

    def train(self, mode: bool = True) -> FusionSCNN:
        super().train(mode)
        if self._frozen:
            self.event_features.eval()
            self.depth_features.eval()
        return self


class PackedInputs(nn.Module):
    """The fusion network behind one input array, ``(N, Fe + Fd, T)``: each stream's (C, H, W)
    flattened, event first. MLflow's PyTorch pyfunc ``predict`` takes a single array (no dict of
    inputs), so the logged fusion model is this wrapper; ``pack`` builds its input."""

    def __init__(self, net: FusionSCNN) -> None:
        super().__init__()
        self.net = net
        self.event_size = int(math.prod(net.event_in_shape))

    @staticmethod
    def pack(x_event: torch.Tensor, x_depth: torch.Tensor) -> torch.Tensor:
        n, t = x_event.shape[0], x_event.shape[-1]
        return torch.cat([x_event.reshape(n, -1, t), x_depth.reshape(n, -1, t)], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t = x.shape[0], x.shape[-1]
        x_event = x[:, : self.event_size].reshape(n, *self.net.event_in_shape, t)
        x_depth = x[:, self.event_size :].reshape(n, *self.net.depth_in_shape, t)
        return self.net(x_event, x_depth)
