"""NIR export of an SCNN or of the fusion network: the graph ``to_graph`` builds and ``export``
writes, with the parameter mapping of ``snnstudy.model.nir`` (whose docstring documents it), and
``without_delays`` for readers with no Delay node."""

from __future__ import annotations

from pathlib import Path

import nir
import numpy as np
import torch
from torch import nn

from .blocks import Conv, Dense, Flatten, Pool
from .network import FusionSCNN
from .neuron import SPIKE_EPS, CubaParams

#: Simulation step (seconds) the exported time constants assume; snnTorch's reader hard-codes it.
DEFAULT_DT = 1e-4
SOURCE = "snnstudy"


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
