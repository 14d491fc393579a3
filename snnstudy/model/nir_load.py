"""NIR import: the SCNN of a graph that ``to_graph`` wrote (or any graph of the same layout), from
the graph (``from_graph``) or a file (``load``); the inverse of the mapping that
``snnstudy.model.nir`` documents."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import nir
import numpy as np
import torch

from .blocks import AxonalDelay
from .network import SCNN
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


def _meta_value(meta: dict, key: str):
    value = meta[key]
    if isinstance(value, bytes):
        return value.decode()
    return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value


def _chain(graph: nir.NIRGraph, where: str) -> list[str]:
    """Node names from the Input to the Output of a graph that must be a simple chain."""
    inputs, outputs = list(graph.inputs), list(graph.outputs)
    if len(inputs) != 1 or len(outputs) != 1:
        raise ValueError(f"{where}: need one Input and one Output node, got {inputs} and {outputs}")
    succ: dict[str, str] = {}
    for a, b in graph.edges:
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
    flat = np.asarray(values, dtype=np.float64).ravel()
    if flat.size == 0 or not np.all(flat == flat[0]):
        raise ValueError(f"{what} must be the same for every neuron")
    return float(flat[0])


def _channel_values(values: np.ndarray, what: str) -> np.ndarray:
    """(C,) from a per-neuron (C, [H, W]) array that is constant within each channel."""
    arr = np.asarray(values, dtype=np.float64)
    per = arr.reshape(arr.shape[0], -1)
    if not np.all(per == per[:, :1]):
        raise ValueError(f"{what} must be constant within each channel")
    return per[:, 0]


def _close(a, b) -> bool:
    return np.allclose(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), rtol=_RTOL, atol=1e-12)


def _neuron_from_node(node: nir.CubaLIF, synapse_bias: np.ndarray | None, dt: float, mode: str,
                      surrogate: dict, where: str) -> tuple[CubaParams, np.ndarray | None]:
    """CubaParams and norm offset (C,) (None: none) of a CubaLIF node, as ``_neuron_node`` wrote."""
    if not np.allclose(node.v_reset, 0.0):
        raise ValueError(f"{where}: v_reset must be 0 (lava resets to 0)")
    tau_syn, tau_mem = _uniform(node.tau_syn, f"{where}: tau_syn"), _uniform(node.tau_mem, f"{where}: tau_mem")
    dc, dv = dt / tau_syn, dt / tau_mem
    if not (_close(node.w_in, tau_syn / dt) and _close(node.r, tau_mem / dt)):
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
    if np.any(node.v_leak != 0):
        leak = -_channel_values(node.v_leak, f"{where}: v_leak") * dv
        offset = leak if offset is None else offset + leak
    threshold = v_th if mode == "exact" else v_th - SPIKE_EPS
    params = CubaParams(threshold=threshold, current_decay=dc, voltage_decay=dv, mode=mode, **surrogate)
    meta = node.metadata or {}
    if all(k in meta for k in ("current_decay", "voltage_decay", "threshold")):
        stored_params = CubaParams(threshold=float(_meta_value(meta, "threshold")),
                                   current_decay=float(_meta_value(meta, "current_decay")),
                                   voltage_decay=float(_meta_value(meta, "voltage_decay")), mode=mode,
                                   **surrogate)
        edc, edv = _decays(stored_params)
        eth = stored_params.threshold_q if stored_params.exact else stored_params.threshold + SPIKE_EPS
        if not (_close(edc, dc) and _close(edv, dv) and _close(eth, v_th)):
            raise ValueError(f"{where}: the NIR parameters disagree with the node's snnstudy metadata (edited?)")
        params = stored_params
        if "norm_offset" in meta:
            stored = np.asarray(meta["norm_offset"], dtype=np.float64).ravel()
            derived = np.zeros_like(stored) if offset is None else offset  # a zero mean writes no bias
            if derived.shape != stored.shape or not np.allclose(stored, derived, rtol=1e-6, atol=1e-7):
                raise ValueError(f"{where}: the norm offset disagrees with the node's snnstudy metadata (edited?)")
            offset = np.asarray(meta["norm_offset"])
    elif mode == "exact":  # back onto lava's grids (the derived values are within rounding of them)
        params = replace(params, threshold=round(v_th * 64) / 64, current_decay=round(dc * 4096) / 4096,
                         voltage_decay=round(dv * 4096) / 4096)
    return params, offset


def _pool_conv(node: nir.Conv2d, where: str) -> float | None:
    """The sum pool's weight if this Conv2d is a channel-diagonal, uniform, stride = kernel conv."""
    w = np.asarray(node.weight)
    k = w.shape[-1]
    if w.shape[-2] != k or k < 2 or tuple(np.atleast_1d(node.stride)) not in ((k, k), (k,)):
        return None
    if w.shape[0] != w.shape[1] or int(node.groups) != 1:
        return None
    value = w[0, 0, 0, 0]
    expected = np.einsum("oi,hw->oihw", np.eye(w.shape[0]), np.full((k, k), value))
    if not np.array_equal(w, expected.astype(w.dtype)) or np.any(np.asarray(node.padding) != 0):
        return None
    if np.any(np.asarray(node.bias) != 0):
        raise ValueError(f"{where}: a sum pool has no bias (lava's pool neuron has no norm)")
    return float(value)


def _pair(value, what: str) -> int:
    arr = np.atleast_1d(np.asarray(value))
    if arr.dtype.kind not in "iu" or not np.all(arr == arr[0]):
        raise ValueError(f"{what} must be one integer for both axes, got {value!r}")
    return int(arr[0])


def _synapse(name: str, node: nir.NIRNode, where: str) -> _Block:
    if isinstance(node, nir.SumPool2d):
        k = _pair(node.kernel_size, f"{where}: kernel_size")
        if _pair(node.stride, f"{where}: stride") != k or _pair(node.padding, f"{where}: padding") != 0:
            raise ValueError(f"{where}: only stride = kernel, unpadded sum pools are supported")
        return _Block("pool", name, kernel=k)
    if isinstance(node, nir.Conv2d):
        pool = _pool_conv(node, where)
        if pool is not None:
            return _Block("pool", name, kernel=node.weight.shape[-1], pool_weight=pool)
        w = np.asarray(node.weight)
        if w.shape[-1] != w.shape[-2] or _pair(node.stride, f"{where}: stride") != 1 \
                or _pair(node.dilation, f"{where}: dilation") != 1 or int(node.groups) != 1:
            raise ValueError(f"{where}: only square, stride-1, undilated, ungrouped convs are supported "
                             "(and channel-diagonal stride-k ones as sum pools)")
        return _Block("conv", name, weight=w, kernel=w.shape[-1], padding=_pair(node.padding, f"{where}: padding"),
                      offset=np.asarray(node.bias))
    if isinstance(node, (nir.Affine, nir.Linear)):
        w = np.asarray(node.weight)
        if w.ndim != 2:
            raise ValueError(f"{where}: weight must be (out, in), got shape {w.shape}")
        return _Block("dense", name, weight=w, offset=np.asarray(node.bias) if isinstance(node, nir.Affine) else None)
    raise ValueError(f"{where}: unsupported node type {type(node).__name__} "
                     "(supported: Conv2d, SumPool2d, Affine, Linear, Flatten, CubaLIF, Delay)")


def _parse(graph: nir.NIRGraph, where: str) -> tuple[tuple[int, int, int], list[_Block], float, str]:
    meta = graph.metadata or {}
    dt = float(_meta_value(meta, "dt")) if "dt" in meta else DEFAULT_DT
    mode = str(_meta_value(meta, "mode")) if "mode" in meta else "float"
    if mode not in ("float", "exact"):
        raise ValueError(f"{where}: metadata mode must be float or exact, got {mode!r}")
    surrogate = {k: float(_meta_value(meta, k)) for k in ("tau_grad", "scale_grad") if k in meta and
                 float(_meta_value(meta, k)) > 0}
    chain = _chain(graph, where)
    in_shape = tuple(int(v) for v in np.asarray(graph.nodes[chain[0]].input_type["input"]).ravel())
    if len(in_shape) != 3:
        raise ValueError(f"{where}: the input must be (C, H, W), got {in_shape}")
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
        steps = np.asarray(delay.delay, dtype=np.float64) / dt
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
            if tuple(block.weight.shape) != b.weight.shape:
                raise ValueError(f"{at}: weight shape {b.weight.shape} does not fit the layer before "
                                 f"(expected {tuple(block.weight.shape)})")
            block.weight.copy_(torch.as_tensor(b.weight, dtype=block.weight.dtype))
            if b.offset is not None:
                block.neuron.running_mean.copy_(torch.as_tensor(b.offset, dtype=block.neuron.running_mean.dtype))
            if b.extra_delay is not None:
                block.delay = AxonalDelay(block.weight.shape[0])
                block.delay.delay.data.copy_(torch.as_tensor(b.extra_delay, dtype=torch.float32))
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
