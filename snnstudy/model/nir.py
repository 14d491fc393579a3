"""NIR (Neuromorphic Intermediate Representation) export of an SCNN, and re-import into snnstudy.

NIR describes a network in continuous time; a simulator picks a step ``dt`` and discretizes. The
SLAYER CUBA block is discrete: one step per input time bin. ``export`` writes the continuous-time
parameters whose forward-Euler discretization at the step ``dt`` (graph metadata ``dt``, default
``DEFAULT_DT`` = 1e-4 s, the step snnTorch's ``import_from_nir`` assumes) is that block exactly.
**A consumer must simulate with forward Euler at exactly that dt, one step per input bin.**

Graph (node names are the SCNN's module names), per spiking block ``B``:
``B`` (synapse) -> ``B_lif`` (CubaLIF) -> ``B_delay`` (Delay), between ``input`` and ``output``:

* sum pool (k x k, stride k, weight ``w``): ``Conv2d`` with weight ``w * eye(C)`` per k x k
  window (a channel-diagonal conv), stride k, no padding, zero bias. snnTorch's reader has no
  ``SumPool2d`` (only an average pool) but reads ``Conv2d``; ``load`` also accepts ``SumPool2d``.
* conv: ``Conv2d`` (weight (out, in, k, k), stride 1, padding p, bias = -norm offset);
* flatten: ``Flatten`` (start_dim 0, end_dim -1 on the unbatched (C, H, W): NIR shapes have no
  batch dimension; C, H, W order, as ``blocks.Flatten``);
* dense: ``Affine`` (weight (out, in), bias = -norm offset).

lava CUBA (decays are the lost fraction per step; ``dc`` current, ``dv`` voltage)::

    U[t] = (1 - dc) U[t-1] + z[t];   V[t] = (1 - dv) Vs[t-1] + U[t] - m;   spike iff V >= theta + eps
    Vs = 0 after a spike;  the block outputs the spikes one step later (out[0] = 0)

NIR CubaLIF, forward Euler at step dt::

    I[t] = (1 - dt/tau_syn) I[t-1] + (dt/tau_syn) w_in S[t]
    v[t] = (1 - dt/tau_mem) v[t-1] + (dt/tau_mem) (v_leak + r I[t]);  spike iff v > v_threshold
    v = v_reset = 0 after a spike

so, equating term by term:

* ``tau_syn = dt / dc``, ``w_in = tau_syn / dt = 1 / dc`` (the current gain dt/tau_syn * w_in = 1);
* ``tau_mem = dt / dv``, ``r = tau_mem / dt = 1 / dv`` (so r I enters v with gain 1), ``v_reset = 0``;
* ``v_threshold = threshold + eps`` (float mode; eps = 0.01/4096: equal up to v == threshold
  exactly); exact mode ``int(64 threshold) / 64``: lava's V >= theta + eps on the 1/4096 grid
  is V > theta, what NIR's strict ">" says;
* the mean-only batch norm's offset ``m`` (eval: running mean; exact mode ``q8`` of it):
  ``bias = -m`` on the synapse when ``dc == 1`` (the default: U = z + bias, exact); otherwise a
  bias would accumulate in the current, so it goes into ``v_leak = -m / dv`` (dt/tau_mem *
  v_leak = -m), which snnTorch's reader rejects ("v_leak not supported");
* the 1-step output delay: a ``Delay`` of ``dt`` per neuron (plus ``d * dt`` where the block has
  lava's axonal delay ``d``); dropout is off at inference and is not exported;
* ``dc == 0`` or ``dv == 0`` (an infinite time constant) has no CubaLIF form: ``export`` refuses.

Exact mode writes lava's fixed-point values: decays ``D = round(4096 d)`` as ``dc = D / 4096``
(retained fraction ``(4096 - D) / 4096``), threshold ``int(64 thr) / 64``, weights ``q8(w) =
round(32 w) / 32`` clamped to [-4, 254/64], pool weight ``q8(w)``, norm offset ``q8(mean)``. The
fixed-point truncations (states in 1/4096, shifts toward zero) are not expressible in NIR: a
float simulator of an exact-mode graph differs from lava only by them.

Each CubaLIF node's metadata holds the lava-dl parameters (``current_decay``, ``voltage_decay``,
``threshold``, ``norm_offset``) and the graph's metadata ``dt``, ``mode``, ``tau_grad``,
``scale_grad``; ``load`` uses them when they agree with the NIR fields (so a round trip is bit
exact), and derives everything from the NIR fields for a graph without them.

For consumers without a ``Delay`` node (snnTorch's ``import_from_nir``) ``without_delays`` drops
the delays: every layer then sees its input one step earlier, so its output spikes differ (the
class decision mostly agrees; see docs/interop.md). The fusion network exports as one graph with
two inputs (``event_input``, ``depth_input``): its head's first dense synapse is split into the two
Affines of its event and depth columns, which NIR sums into the same CubaLIF.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import nir
import numpy as np
import torch
from torch import nn

from .blocks import AxonalDelay, Conv, Dense, Flatten, Pool
from .network import SCNN, FusionSCNN
from .neuron import MAX_DELAY, SPIKE_EPS, CubaParams

#: Simulation step (seconds) the exported time constants assume; snnTorch's reader hard-codes it.
DEFAULT_DT = 1e-4
SOURCE = "snnstudy"
_RTOL = 1e-9


# ---------------------------------------------------------------------------------------------
# export


def _decays(params: CubaParams) -> tuple[float, float]:
    """(dc, dv): the per-step lost fractions the neuron really uses (exact mode: D / 4096)."""
    return 1.0 - params.retain_current, 1.0 - params.retain_voltage


def _neuron_node(params: CubaParams, shape: tuple[int, ...], offset: np.ndarray | None, dt: float,
                 where: str) -> tuple[nir.CubaLIF, np.ndarray | None]:
    """The CubaLIF node of a block, and the synapse bias (None: no norm or offset in v_leak)."""
    dc, dv = _decays(params)
    if dc == 0.0 or dv == 0.0:
        raise ValueError(f"{where}: current_decay {params.current_decay} / voltage_decay "
                         f"{params.voltage_decay} give an infinite NIR time constant (no CubaLIF form)")
    ones = np.ones(shape, dtype=np.float64)
    tau_syn, tau_mem = dt / dc, dt / dv
    v_leak = np.zeros(shape)
    bias = None
    if offset is not None:
        if dc == 1.0:
            bias = -offset
        else:
            v_leak = -_per_channel(offset, shape) / dv
    theta = params.threshold_q if params.exact else params.threshold + SPIKE_EPS
    meta = {"current_decay": float(params.current_decay), "voltage_decay": float(params.voltage_decay),
            "threshold": float(params.threshold)}
    if offset is not None:
        meta["norm_offset"] = np.asarray(offset)
    node = nir.CubaLIF(tau_syn=tau_syn * ones, tau_mem=tau_mem * ones, r=(tau_mem / dt) * ones,
                       v_leak=v_leak, v_threshold=theta * ones, v_reset=np.zeros(shape),
                       w_in=(tau_syn / dt) * ones, metadata=meta)
    return node, bias


def _per_channel(values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Per-channel values (C,) broadcast over the neuron shape (C, [H, W])."""
    return np.broadcast_to(np.asarray(values, dtype=np.float64).reshape(-1, *([1] * (len(shape) - 1))),
                           shape).copy()


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


def _offset(block) -> np.ndarray | None:
    neuron = block.neuron
    return _array(neuron.norm_offset()) if neuron.norm else None


def _delay_node(block, shape: tuple[int, ...], dt: float) -> nir.Delay:
    steps = np.ones(shape)
    if getattr(block, "delay", None) is not None:
        steps = steps + _per_channel(_array(block.delay.integer_delay()), shape)
    return nir.Delay(delay=steps * dt)


def _stream(nodes: dict, blocks, in_shape, dt: float, dtype, prefix: str = "", split: dict | None = None):
    """Add the nodes of one chain of blocks after the Input node ``prefix + "input"``; returns
    (edges, the last node, the output shape, the neuron params). ``split``: {block name: [(node
    suffix, weight columns, carries the bias)]} cuts a Dense synapse into Affines that feed the same
    neuron (the fusion head's first dense: one part per extractor; NIR sums a node's inputs)."""
    c, h, w = ([int(v) for v in in_shape] + [None, None])[:3]  # (C, H, W), or (F,) after a Flatten

    def parts_of(name):
        return (split or {}).get(name.removeprefix(prefix))

    edges: list[tuple[str, str]] = []
    tails = [f"{prefix}input"]
    params = None
    for name, block in blocks:
        name = prefix + name
        if isinstance(block, Flatten):
            nodes[name] = nir.Flatten(input_type={"input": np.array([c, h, w])}, start_dim=0, end_dim=-1)
            edges += [(t, name) for t in tails]
            tails = [name]
            c, h, w = c * h * w, None, None
            continue
        if not isinstance(getattr(block.neuron, "params", None), CubaParams):
            raise TypeError(f"{name}: the neuron model {type(block.neuron).__name__} has no NIR form "
                            "(NIR export maps CUBA LIF neurons)")
        params = params or block.neuron.params
        in_hw = (h, w)
        if isinstance(block, Pool):
            k = block.kernel
            h, w = h // k, w // k
            shape = (c, h, w)
            lif, bias = _neuron_node(block.neuron.params, shape, None, dt, name)
            weight = np.einsum("oi,hw->oihw", np.eye(c), np.full((k, k), block.pool_weight()))
            synapses = {name: nir.Conv2d(input_shape=in_hw, weight=weight.astype(dtype), stride=k, padding=0,
                                         dilation=1, groups=1, bias=np.zeros(c, dtype=dtype))}
        elif isinstance(block, Conv):
            k, pad = block.kernel, block.padding
            c, h, w = block.out_channels, h + 2 * pad - k + 1, w + 2 * pad - k + 1
            shape = (c, h, w)
            weight = _array(block.effective_weight())
            lif, bias = _neuron_node(block.neuron.params, shape, _offset(block), dt, name)
            synapses = {name: nir.Conv2d(input_shape=in_hw, weight=weight, stride=1, padding=pad, dilation=1,
                                         groups=1, bias=_bias(bias, c, weight.dtype))}
        elif isinstance(block, Dense):
            c = block.out_features
            shape = (c,)
            weight = _array(block.effective_weight())
            lif, bias = _neuron_node(block.neuron.params, shape, _offset(block), dt, name)
            parts = parts_of(name)
            if parts:
                synapses = {f"{name}_{suffix}": nir.Affine(weight=weight[:, cols],
                                                           bias=_bias(bias if with_bias else None, c, weight.dtype))
                            for suffix, cols, with_bias in parts}
            else:
                synapses = {name: nir.Affine(weight=weight, bias=_bias(bias, c, weight.dtype))}
        else:
            raise TypeError(f"{name}: cannot export block {type(block).__name__} to NIR")
        nodes.update(synapses)
        nodes[f"{name}_lif"], nodes[f"{name}_delay"] = lif, _delay_node(block, shape, dt)
        if not parts_of(name):  # a split synapse's parts are wired by the caller, one per input stream
            edges += [(t, next(iter(synapses))) for t in tails]
        edges += [(syn, f"{name}_lif") for syn in synapses] + [(f"{name}_lif", f"{name}_delay")]
        tails = [f"{name}_delay"]
    return edges, tails[0], (c,) if h is None else (c, h, w), params


def _weight_dtype(net: nn.Module) -> np.dtype:
    return np.dtype(str(next(net.parameters()).dtype).removeprefix("torch."))


def _meta(params, dt: float, **extra) -> dict:
    return {"source": SOURCE, "dt": float(dt), "mode": params.mode if params else "float",
            "tau_grad": float(params.tau_grad) if params else 0.0,
            "scale_grad": float(params.scale_grad) if params else 0.0, **extra}


def to_graph(net: nn.Module, dt: float = DEFAULT_DT) -> nir.NIRGraph:
    """The NIR graph of an SCNN (one input) or of the fusion network (two inputs, ``event_input``
    and ``depth_input``), with its inference (eval-mode) semantics."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0 seconds, got {dt!r}")
    if isinstance(net, FusionSCNN):
        return _fusion_graph(net, dt)
    if not all(hasattr(net, a) for a in ("features", "head", "in_shape")):
        raise TypeError(f"{type(net).__name__} has no NIR form (need an SCNN: features, head, in_shape)")
    c, h, w = (int(v) for v in net.in_shape)
    nodes: dict[str, nir.NIRNode] = {"input": nir.Input(input_type={"input": np.array([c, h, w])})}
    edges, last, shape, params = _stream(nodes, [*net.features.named_children(), *net.head.named_children()],
                                         net.in_shape, dt, _weight_dtype(net))
    nodes["output"] = nir.Output(output_type={"output": np.array(shape)})
    return nir.NIRGraph(nodes=nodes, edges=[*edges, (last, "output")], metadata=_meta(params, dt))


def _fusion_graph(net: FusionSCNN, dt: float) -> nir.NIRGraph:
    """Each extractor's chain after its own Input (node names prefixed ``event_`` / ``depth_``);
    the head's first dense synapse, whose input is the two feature vectors concatenated, becomes
    two Affines (its event and depth columns; the norm offset's bias in the event one) into one
    CubaLIF."""
    nodes: dict[str, nir.NIRNode] = {}
    edges, tails = [], []
    for stream, features, shape in (("event", net.event_features, net.event_in_shape),
                                    ("depth", net.depth_features, net.depth_in_shape)):
        nodes[f"{stream}_input"] = nir.Input(input_type={"input": np.array([int(v) for v in shape])})
        e, last, _, params = _stream(nodes, list(features.named_children()), shape, dt, _weight_dtype(net),
                                     prefix=f"{stream}_")
        edges += e
        tails.append(last)
    fe = net.event_feature_size
    first = next(iter(net.head.named_children()))[0]
    split = {first: [("event", slice(0, fe), True), ("depth", slice(fe, None), False)]}
    e, last, shape, _ = _stream(nodes, list(net.head.named_children()), (net.feature_size,), dt,
                                _weight_dtype(net), split=split)
    edges += [(tail, f"{first}_{stream}") for tail, stream in zip(tails, ("event", "depth"), strict=True)] + e
    nodes["output"] = nir.Output(output_type={"output": np.array(shape)})
    edges.append((last, "output"))
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata=_meta(net.params, dt, inputs=["event_input",
                                                                                      "depth_input"]))


def unsupported(net: nn.Module) -> str | None:
    """Why ``net`` has no NIR form (the fusion network, a decay of 0), or None when it has one."""
    try:
        to_graph(net)
    except (TypeError, ValueError) as exc:
        return str(exc)
    return None


def _bias(bias: np.ndarray | None, channels: int, dtype) -> np.ndarray:
    return np.zeros(channels, dtype=dtype) if bias is None else np.asarray(bias, dtype=dtype)


def export(net: nn.Module, path: str | Path, dt: float = DEFAULT_DT) -> Path:
    """Write ``net`` (an event or depth SCNN, as it is now, in inference semantics) as a NIR file."""
    graph = to_graph(net, dt)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    nir.write(path, graph)
    return path


def without_delays(graph: nir.NIRGraph) -> nir.NIRGraph:
    """The graph with its Delay nodes bypassed, for readers that have none (snnTorch). Not the
    same network: every layer sees its input one step earlier (see the module docstring)."""
    delays = {k for k, n in graph.nodes.items() if isinstance(n, nir.Delay)}
    succ = {a: b for a, b in graph.edges}

    def skip(name: str) -> str:
        while name in delays:
            name = succ[name]
        return name

    nodes = {k: n for k, n in graph.nodes.items() if k not in delays}
    edges = [(a, skip(b)) for a, b in graph.edges if a not in delays]
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata=dict(graph.metadata))


# ---------------------------------------------------------------------------------------------
# load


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
