"""NIR import: the SCNN of a graph that ``to_graph`` wrote (or any graph of the same layout), from
the graph (``from_graph``) or a file (``load``); the inverse of the mapping that
``snnstudy.model.nir`` documents."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import nir
import numpy as np
import torch

from snnstudy.errors import ConfigError

from .blocks import AxonalDelay
from .network import SCNN, layer_sizes
from .neuron import MAX_DELAY, SPIKE_EPS, CubaParams
from .nir_export import DEFAULT_DT, _decays

_RTOL = 1e-9


@dataclass
class _Block:
    kind: str  # pool, conv, flatten, dense
    name: str
    weight: np.ndarray | None = None
    kernel: int = 0
    padding: int = 0
    pool_weight: float = 1.0
    params: CubaParams | None = None
    offset: np.ndarray | None = None
    extra_delay: np.ndarray | None = None  # per channel, steps beyond the block's own 1


#: Bounds on the integers a graph declares (sizes, kernel sizes, padding).
MAX_SIZE = 2**31 - 1


def _meta_value(meta: dict, key: str):
    value = meta[key]
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value


def _real(value, what: str) -> np.ndarray:
    """``value`` as an array of finite real numbers (its own dtype kept), else a ValueError naming ``what``."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{what} must be real numbers, got {arr.dtype} {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} holds NaN or infinite values")
    return arr


def _meta_number(meta: dict, key: str, where: str) -> float:
    arr = np.asarray(_meta_value(meta, key))
    if arr.shape != ():
        raise ValueError(f"{where}: metadata {key} must be one number, got shape {arr.shape}")
    return float(_real(arr, f"{where}: metadata {key}"))


def _chain(graph: nir.NIRGraph, where: str) -> list[str]:
    """Node names from the Input to the Output of a graph that must be a simple chain."""
    inputs, outputs = list(graph.inputs), list(graph.outputs)
    if len(inputs) != 1 or len(outputs) != 1:
        raise ValueError(f"{where}: need one Input and one Output node, got {inputs} and {outputs}")
    succ: dict[str, str] = {}
    for a, b in graph.edges:
        if a not in graph.nodes or b not in graph.nodes:
            raise ValueError(f"{where}: edge ({a!r}, {b!r}) names a node the graph does not have")
        if a in succ:
            raise ValueError(f"{where}: node {a!r} has several successors; only a chain of layers is supported")
        succ[a] = b
    chain = [inputs[0]]
    while chain[-1] != outputs[0]:
        if chain[-1] not in succ or len(chain) > len(graph.nodes):
            raise ValueError(f"{where}: no path from {inputs[0]!r} to {outputs[0]!r} through a chain")
        chain.append(succ[chain[-1]])
    if len(chain) != len(graph.nodes):
        raise ValueError(f"{where}: nodes off the input-output chain: {sorted(set(graph.nodes) - set(chain))}")
    return chain


def _uniform(values: np.ndarray, what: str) -> float:
    flat = _real(values, what).astype(np.float64).ravel()
    if flat.size == 0 or not np.all(flat == flat[0]):
        raise ValueError(f"{what} must be the same for every neuron")
    return float(flat[0])


def _channel_values(values: np.ndarray, what: str) -> np.ndarray:
    """(C,) from a per-neuron (C, [H, W]) array that is constant within each channel."""
    arr = _real(values, what).astype(np.float64)
    if arr.ndim == 0 or arr.size == 0:
        raise ValueError(f"{what} must be per neuron, (C, [H, W]), got shape {arr.shape}")
    per = arr.reshape(arr.shape[0], -1)
    if not np.all(per == per[:, :1]):
        raise ValueError(f"{what} must be constant within each channel")
    return per[:, 0]


def _close(a, b) -> bool:
    return np.allclose(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), rtol=_RTOL, atol=1e-12)


def _neuron_from_node(node: nir.CubaLIF, synapse_bias: np.ndarray | None, dt: float, mode: str,
                      surrogate: dict, where: str) -> tuple[CubaParams, np.ndarray | None]:
    """CubaParams and norm offset (C,) (None: none) of a CubaLIF node, as ``_neuron_node`` wrote."""
    if not np.allclose(_real(node.v_reset, f"{where}: v_reset"), 0.0):
        raise ValueError(f"{where}: v_reset must be 0 (lava resets to 0)")
    tau_syn, tau_mem = _uniform(node.tau_syn, f"{where}: tau_syn"), _uniform(node.tau_mem, f"{where}: tau_mem")
    if not (tau_syn > 0 and tau_mem > 0):
        raise ValueError(f"{where}: tau_syn = {tau_syn} and tau_mem = {tau_mem} must be > 0")
    dc, dv = dt / tau_syn, dt / tau_mem
    w_in, r = _real(node.w_in, f"{where}: w_in"), _real(node.r, f"{where}: r")
    if not (_close(w_in, tau_syn / dt) and _close(r, tau_mem / dt)):
        raise ValueError(f"{where}: need w_in = tau_syn/dt and r = tau_mem/dt (unit gains) at dt={dt}")
    if not (0.0 < dc <= 1.0 and 0.0 < dv <= 1.0):
        raise ValueError(f"{where}: dt/tau_syn = {dc} and dt/tau_mem = {dv} must be in (0, 1] at dt={dt}")
    v_th = _uniform(node.v_threshold, f"{where}: v_threshold")
    offset = None
    if synapse_bias is not None and np.any(synapse_bias != 0):
        if not _close(dc, 1.0):
            raise ValueError(f"{where}: a synapse bias with tau_syn != dt accumulates in the current; "
                             "snnstudy's norm offset needs it in v_leak")
        offset = -np.asarray(synapse_bias, dtype=np.float64)
    if np.any(_real(node.v_leak, f"{where}: v_leak") != 0):
        leak = -_channel_values(node.v_leak, f"{where}: v_leak") * dv
        if offset is not None and offset.shape != leak.shape:
            raise ValueError(f"{where}: v_leak has {leak.size} channels but the synapse bias {offset.size}")
        offset = leak if offset is None else offset + leak
    threshold = v_th if mode == "exact" else v_th - SPIKE_EPS
    params = _params(where, threshold=threshold, current_decay=dc, voltage_decay=dv, mode=mode, **surrogate)
    meta = node.metadata or {}
    if all(k in meta for k in ("current_decay", "voltage_decay", "threshold")):
        stored_params = _params(where, **{k: _meta_number(meta, k, where) for k in
                                          ("threshold", "current_decay", "voltage_decay")}, mode=mode, **surrogate)
        edc, edv = _decays(stored_params)
        eth = stored_params.threshold_q if stored_params.exact else stored_params.threshold + SPIKE_EPS
        if not (_close(edc, dc) and _close(edv, dv) and _close(eth, v_th)):
            raise ValueError(f"{where}: the NIR parameters disagree with the node's snnstudy metadata (edited?)")
        params = stored_params
        if "norm_offset" in meta:
            stored = _real(meta["norm_offset"], f"{where}: metadata norm_offset").astype(np.float64).ravel()
            derived = np.zeros_like(stored) if offset is None else offset  # a zero mean writes no bias
            if derived.shape != stored.shape or not np.allclose(stored, derived, rtol=1e-6, atol=1e-7):
                raise ValueError(f"{where}: the norm offset disagrees with the node's snnstudy metadata (edited?)")
            offset = np.asarray(meta["norm_offset"])
    elif mode == "exact":  # back onto lava's grids (the derived values are within rounding of them)
        params = _params(where, **{**vars(params), "threshold": round(v_th * 64) / 64,
                                   "current_decay": round(dc * 4096) / 4096, "voltage_decay": round(dv * 4096) / 4096})
    return params, offset


def _params(where: str, **kw) -> CubaParams:
    """CubaParams whose complaint (a threshold <= 0, a decay outside [0, 1]) names the node."""
    try:
        return CubaParams(**kw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _pool_conv(node: nir.Conv2d, w: np.ndarray, groups: int, where: str) -> float | None:
    """The sum pool's weight if this Conv2d (weight ``w``, checked) is a channel-diagonal, uniform,
    stride = kernel conv."""
    k = w.shape[-1]
    if w.shape[-2] != k or k < 2 or tuple(np.atleast_1d(node.stride)) not in ((k, k), (k,)):
        return None
    if w.shape[0] != w.shape[1] or groups != 1:
        return None
    value = w[0, 0, 0, 0]
    expected = np.einsum("oi,hw->oihw", np.eye(w.shape[0]), np.full((k, k), value))
    if not np.array_equal(w, expected.astype(w.dtype)) or np.any(np.asarray(node.padding) != 0):
        return None
    if np.any(np.asarray(node.bias) != 0):
        raise ValueError(f"{where}: a sum pool has no bias (lava's pool neuron has no norm)")
    return float(value)


def _pair(value, what: str, lo: int = 0, hi: int = MAX_SIZE, sizes=(1, 2)) -> int:
    """One integer in [lo, hi], given once or (sizes (1, 2)) once per axis."""
    arr = np.atleast_1d(np.asarray(value))
    if arr.dtype.kind not in "iu" or arr.ndim != 1 or arr.size not in sizes or not np.all(arr == arr[0]):
        raise ValueError(f"{what} must be one integer{' for both axes' * (2 in sizes)}, got {value!r:.80}")
    if not lo <= int(arr[0]) <= hi:
        raise ValueError(f"{what} must be in [{lo}, {hi}], got {int(arr[0])}")
    return int(arr[0])


def _weight(node: nir.NIRNode, ndim: int, where: str) -> np.ndarray:
    w = _real(node.weight, f"{where}: weight")
    if w.ndim != ndim or 0 in w.shape:
        raise ValueError(f"{where}: weight must be {'(out, in, k, k)' if ndim == 4 else '(out, in)'}, "
                         f"got shape {w.shape}")
    return w


def _bias(node: nir.NIRNode, channels: int, where: str) -> np.ndarray:
    bias = _real(node.bias, f"{where}: bias")
    if bias.shape != (channels,):
        raise ValueError(f"{where}: bias must be ({channels},), one per output channel, got shape {bias.shape}")
    return bias


def _synapse(name: str, node: nir.NIRNode, where: str) -> _Block:
    if isinstance(node, nir.SumPool2d):
        k = _pair(node.kernel_size, f"{where}: kernel_size", 2)  # SCNN leaves a 1 x 1 pool out
        if _pair(node.stride, f"{where}: stride") != k or _pair(node.padding, f"{where}: padding") != 0:
            raise ValueError(f"{where}: only stride = kernel, unpadded sum pools are supported")
        return _Block("pool", name, kernel=k)
    if isinstance(node, nir.Conv2d):
        w = _weight(node, 4, where)
        bias, groups = _bias(node, w.shape[0], where), _pair(node.groups, f"{where}: groups", 1, sizes=(1,))
        pool = _pool_conv(node, w, groups, where)
        if pool is not None:
            return _Block("pool", name, kernel=w.shape[-1], pool_weight=pool)
        if w.shape[-1] != w.shape[-2] or _pair(node.stride, f"{where}: stride") != 1 \
                or _pair(node.dilation, f"{where}: dilation") != 1 or groups != 1:
            raise ValueError(f"{where}: only square, stride-1, undilated, ungrouped convs are supported "
                             "(and channel-diagonal stride-k ones as sum pools)")
        # padding beyond k - 1 only adds outputs that see nothing but zeros
        padding = _pair(node.padding, f"{where}: padding", 0, w.shape[-1] - 1)
        return _Block("conv", name, weight=w, kernel=w.shape[-1], padding=padding, offset=bias)
    if isinstance(node, (nir.Affine, nir.Linear)):
        w = _weight(node, 2, where)
        return _Block("dense", name, weight=w,
                      offset=_bias(node, w.shape[0], where) if isinstance(node, nir.Affine) else None)
    raise ValueError(f"{where}: unsupported node type {type(node).__name__} "
                     "(supported: Conv2d, SumPool2d, Affine, Linear, Flatten, CubaLIF, Delay)")


def _parse(graph: nir.NIRGraph, where: str) -> tuple[tuple[int, int, int], list[_Block], float, str]:
    meta = graph.metadata or {}
    dt = _meta_number(meta, "dt", where) if "dt" in meta else DEFAULT_DT
    if dt <= 0:
        raise ValueError(f"{where}: metadata dt must be > 0, got {dt}")
    mode = str(_meta_value(meta, "mode")) if "mode" in meta else "float"
    if mode not in ("float", "exact"):
        raise ValueError(f"{where}: metadata mode must be float or exact, got {mode[:40]!r}")
    surrogate = {k: v for k in ("tau_grad", "scale_grad") if k in meta and (v := _meta_number(meta, k, where)) > 0}
    chain = _chain(graph, where)
    shape = np.asarray((graph.nodes[chain[0]].input_type or {}).get("input"))
    if shape.dtype.kind not in "iu" or shape.size != 3 or not np.all((shape >= 1) & (shape <= MAX_SIZE)):
        raise ValueError(f"{where}: node {chain[0]!r}: the input must be (C, H, W) of positive integers, "
                         f"got {shape.tolist()!r:.80}")
    in_shape = tuple(int(v) for v in shape.ravel())
    blocks: list[_Block] = []
    i = 1
    while i < len(chain) - 1:
        name, node = chain[i], graph.nodes[chain[i]]
        at = f"{where}: node {name!r}"
        if isinstance(node, nir.Flatten):
            blocks.append(_Block("flatten", name))
            i += 1
            continue
        block = _synapse(name, node, at)
        lif = graph.nodes[chain[i + 1]] if i + 1 < len(chain) else None
        delay = graph.nodes[chain[i + 2]] if i + 2 < len(chain) else None
        if not isinstance(lif, nir.CubaLIF) or not isinstance(delay, nir.Delay):
            raise ValueError(f"{at}: a synapse must be followed by CubaLIF and Delay nodes (a SLAYER block)")
        lif_at = f"{where}: node {chain[i + 1]!r}"
        block.params, block.offset = _neuron_from_node(lif, block.offset, dt, mode, surrogate, lif_at)
        steps = _real(delay.delay, f"{where}: node {chain[i + 2]!r}: delay").astype(np.float64) / dt
        if not np.allclose(steps, np.round(steps), atol=1e-6) or np.any(np.round(steps) < 1):
            raise ValueError(f"{where}: node {chain[i + 2]!r}: delays must be whole steps of dt={dt}, at least 1")
        extra = _channel_values(np.round(steps) - 1, f"{where}: node {chain[i + 2]!r}: delay")
        if np.any(extra > MAX_DELAY):
            raise ValueError(f"{where}: node {chain[i + 2]!r}: delays beyond {MAX_DELAY + 1} steps")
        if np.any(extra != 0):
            if block.kind == "pool":
                raise ValueError(f"{where}: node {chain[i + 2]!r}: a sum pool has no axonal delay (one step only)")
            block.extra_delay = extra
        blocks.append(block)
        i += 3
    return in_shape, blocks, dt, mode


#: SCNN's layout: (slot, kind, optional).
_SLOTS = (("input_pool", "pool", True), ("conv1", "conv", False), ("pool1", "pool", True),
          ("conv2", "conv", False), ("pool2", "pool", True), ("flatten", "flatten", False),
          ("dense1", "dense", False), ("dense2", "dense", False))


def _fit_slots(blocks: list[_Block], where: str) -> dict[str, _Block]:
    fitted: dict[str, _Block] = {}
    rest = list(blocks)
    for slot, kind, optional in _SLOTS:
        if rest and rest[0].kind == kind:
            fitted[slot] = rest.pop(0)
        elif not optional:
            break
    if len(fitted) < sum(not o for _, _, o in _SLOTS) or rest:
        kinds = [b.kind for b in blocks]
        raise ValueError(f"{where}: layers {kinds} are not an SCNN's "
                         "([pool] conv [pool] conv [pool] flatten dense dense)")
    return fitted


def _check_fit(in_shape: tuple[int, int, int], fitted: dict[str, _Block], topology: dict, where: str) -> None:
    """Each weight, norm offset and delay fits what the layer before gives, checked before SCNN
    allocates layers sized by the declared input (a few bytes could declare a huge one)."""
    try:
        *_, (_, h, w) = layer_sizes(in_shape[1:], topology)
    except ConfigError as exc:  # a kernel or pool that leaves no map
        raise ValueError(f"{where}: node {fitted[exc.key.split('.')[1]].name!r}: {exc.allowed}") from None
    c = in_shape[0]
    for slot in ("conv1", "conv2", "dense1", "dense2"):
        b = fitted[slot]
        want = (b.weight.shape[0], c * h * w if slot == "dense1" else c, *b.weight.shape[2:])
        if b.weight.shape != want:
            raise ValueError(f"{where}: node {b.name!r}: weight shape {b.weight.shape} does not fit the layer "
                             f"before (expected {want})")
        for what, values in (("norm offset (bias or v_leak)", b.offset), ("delay", b.extra_delay)):
            if values is not None and values.shape != (want[0],):
                raise ValueError(f"{where}: node {b.name!r}: {what} has shape {values.shape}, not one value per "
                                 f"output channel ({want[0]},)")
        c = want[0]


def from_graph(graph: nir.NIRGraph, where: str = "NIR graph") -> SCNN:
    """Rebuild the SCNN (eval mode, dropout 0) of a graph as ``to_graph`` writes it."""
    in_shape, blocks, _dt, _mode = _parse(graph, where)
    fitted = _fit_slots(blocks, where)
    topology = {slot: b.kernel for slot, b in fitted.items() if b.kind == "pool"}
    for slot in ("conv1", "conv2"):
        b = fitted[slot]
        topology[slot] = {"channels": int(b.weight.shape[0]), "kernel": b.kernel, "padding": b.padding}
    topology["dense"] = int(fitted["dense1"].weight.shape[0])
    n_classes = int(fitted["dense2"].weight.shape[0])
    spiking = [b for b in fitted.values() if b.kind != "flatten"]
    norm = any(b.offset is not None for b in spiking)
    _check_fit(in_shape, fitted, topology, where)
    net = SCNN(in_shape, n_classes, topology, spiking[0].params, dropout=0.0, norm=norm)
    if any(b.weight is not None and b.weight.dtype == np.float64 for b in spiking):
        net = net.double()
    modules = dict(net.features.named_children()) | dict(net.head.named_children())
    with torch.no_grad():
        for slot, b in fitted.items():
            if b.kind == "flatten":
                continue
            block = modules[slot]
            block.neuron.params = b.params
            at = f"{where}: node {b.name!r}"
            if b.kind == "pool":
                if b.offset is not None and np.any(b.offset != 0):
                    raise ValueError(f"{at}: a sum pool's neuron has no norm offset (v_leak must be 0)")
                block.weight_scale = b.pool_weight
                continue
            block.weight.copy_(torch.as_tensor(b.weight, dtype=block.weight.dtype))
            if b.offset is not None:
                block.neuron.running_mean.copy_(torch.as_tensor(b.offset, dtype=block.neuron.running_mean.dtype))
            if b.extra_delay is not None:
                block.delay = AxonalDelay(block.weight.shape[0])
                block.delay.delay.data.copy_(torch.as_tensor(b.extra_delay, dtype=torch.float32))
    for key, value in net.state_dict().items():  # finite in the graph, but too large for float32
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{where}: node {key.split('.')[1]!r}: values too large for {value.dtype} ({key})")
    return net.eval()


#: The most a NIR file may declare in all (the paper's networks are a few MB).
MAX_FILE_BYTES = 1 * 2**30


def load(path: str | Path) -> SCNN:
    """Rebuild the SCNN of a NIR file written by ``export`` (or any graph of the same layout)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such NIR file")
    from snnstudy.hdf5 import check_file

    try:
        check_file(path, MAX_FILE_BYTES)  # before nir.read allocates what the file declares
    except OSError as exc:
        raise ValueError(f"{path}: not a readable NIR file ({type(exc).__name__}: {exc})") from exc
    try:
        graph = nir.read(path)
    except Exception as exc:  # h5py / nir raise many types for a foreign or broken file
        raise ValueError(f"{path}: not a readable NIR file ({type(exc).__name__}: {exc})") from exc
    return from_graph(graph, str(path))
