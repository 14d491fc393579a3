"""NIR export/import: the documented parameter mapping, a bit-exact round trip, and the same
network run by a second simulator that reads NIR (snnTorch)."""

import contextlib
import io

import nir
import nirtorch
import numpy as np
import pytest
import snntorch
import torch
from conftest import (
    SMALL_TOPO,
    expect_missing_and_foreign_named,
    expect_one_line_error_after_edit,
    replace_dataset,
    trained_scnn,
)
from snntorch import import_nir
from torch import nn

import snnstudy.nir as snir
from snnstudy.model import SCNN, CubaParams, FusionSCNN, SpikeRate, predict
from snnstudy.model.blocks import AxonalDelay, quantize_8bit
from snnstudy.model.event import as_exact
from snnstudy.model.neuron import SPIKE_EPS

DECAYS = CubaParams(current_decay=0.75, voltage_decay=0.2)  # current memory: the offset goes to v_leak


def spikes_in(n=4, t=40, seed=0, shape=(2, 16, 16)):
    gen = torch.Generator().manual_seed(seed)
    rate = torch.rand(n, 1, 1, 1, 1, generator=gen) * 0.3
    return (torch.rand(n, *shape, t, generator=gen) < rate).to(torch.uint8)


def test_graph_nodes_and_the_float_parameter_mapping(tmp_path):
    net = trained_scnn(CubaParams())
    g = nir.read(snir.export(net, tmp_path / "m.nir"))
    assert [type(g.nodes[k]).__name__ for k in ("input", "input_pool", "input_pool_lif", "input_pool_delay",
                                                 "conv1", "flatten", "dense1", "dense2_lif", "output")] == \
        ["Input", "Conv2d", "CubaLIF", "Delay", "Conv2d", "Flatten", "Affine", "CubaLIF", "Output"]
    assert ("conv2_delay", "flatten") in g.edges and ("dense2_delay", "output") in g.edges
    dt = snir.DEFAULT_DT
    assert float(g.metadata["dt"]) == dt and g.metadata["mode"] in ("float", b"float")
    # sum pool as a channel-diagonal conv of ones, stride = kernel
    pool = g.nodes["input_pool"]
    assert pool.weight.shape == (2, 2, 2, 2) and list(pool.stride) == [2, 2]
    assert np.array_equal(pool.weight[0, 0], np.ones((2, 2))) and not pool.weight[0, 1].any()
    conv = g.nodes["conv1"]
    assert np.array_equal(conv.weight, net.features.conv1.weight.detach().numpy())
    assert np.array_equal(conv.bias, -net.features.conv1.neuron.running_mean.numpy()) and conv.bias.any()
    lif = g.nodes["conv1_lif"]
    assert lif.tau_syn.shape == (4, 8, 8)
    # dc = 1, dv = 0.3: tau_syn = dt, tau_mem = dt / 0.3, unit gains, threshold + eps, no leak
    assert np.allclose(lif.tau_syn, dt) and np.allclose(lif.tau_mem, dt / 0.3)
    assert np.allclose(lif.w_in, 1.0) and np.allclose(lif.r, 1 / 0.3)
    assert np.allclose(lif.v_threshold, 1.25 + SPIKE_EPS, rtol=0, atol=1e-12)
    assert not lif.v_leak.any() and not lif.v_reset.any()
    assert np.allclose(g.nodes["dense1_delay"].delay, dt)
    assert g.nodes["dense2"].weight.shape == (5, 16) and list(g.nodes["output"].output_type["output"]) == [5]


def test_exact_mode_writes_lavas_fixed_point_values(tmp_path):
    net = as_exact(trained_scnn(CubaParams(threshold=1.3, voltage_decay=0.3)))
    g = nir.read(snir.export(net, tmp_path / "m.nir"))
    conv = g.nodes["conv1"]
    w = quantize_8bit(net.features.conv1.weight.detach())
    assert np.array_equal(conv.weight, w.numpy()) and np.all((conv.weight * 32) % 1 == 0)
    assert np.array_equal(conv.bias, -quantize_8bit(net.features.conv1.neuron.running_mean).numpy())
    lif, dt = g.nodes["conv1_lif"], snir.DEFAULT_DT
    dv = 1229 / 4096  # round(4096 * 0.3)
    assert np.allclose(dt / lif.tau_mem, dv, rtol=1e-12) and np.allclose(lif.r, 1 / dv, rtol=1e-12)
    assert np.all(lif.v_threshold == int(1.3 * 64) / 64)  # 83/64
    assert g.metadata["mode"] in ("exact", b"exact")


def test_current_memory_puts_the_norm_offset_into_v_leak(tmp_path):
    net = trained_scnn(DECAYS)
    g = snir.to_graph(net)
    conv, lif = g.nodes["conv1"], g.nodes["conv1_lif"]
    assert not conv.bias.any()
    mean = net.features.conv1.neuron.running_mean.numpy().astype(np.float64)
    assert np.allclose(lif.v_leak[:, 3, 5], -mean / 0.2) and np.allclose(lif.tau_syn, snir.DEFAULT_DT / 0.75)
    assert np.allclose(lif.w_in, 1 / 0.75)


@pytest.mark.parametrize("params", [CubaParams(), DECAYS], ids=["dc1", "dc075"])
@pytest.mark.parametrize("exact", [False, True], ids=["float", "exact"])
def test_round_trip_gives_the_same_spikes(tmp_path, params, exact):
    net = trained_scnn(params)
    if exact:
        net = as_exact(net)
    back = snir.load(snir.export(net, tmp_path / "m.nir"))
    assert isinstance(back, SCNN) and not back.training
    assert back.params == net.params and back.in_shape == net.in_shape
    x = spikes_in()
    with torch.no_grad():
        ref, out = net(x), back(x)
    assert ref.sum() > 20 and torch.equal(out, ref)


def test_round_trip_keeps_an_axonal_delay_and_a_pool_weight(tmp_path):
    net = trained_scnn(CubaParams())
    net.features.input_pool.weight_scale = 1.5
    block = net.head.dense1
    block.delay = AxonalDelay(16)
    with torch.no_grad():
        block.delay.delay.copy_(torch.arange(16.0) % 4)
    g = snir.to_graph(net)
    assert np.allclose(g.nodes["dense1_delay"].delay / snir.DEFAULT_DT, 1 + np.arange(16) % 4)
    back = snir.load(snir.export(net, tmp_path / "m.nir"))
    x = spikes_in()
    with torch.no_grad():
        assert torch.equal(back(x), net(x))
    assert back.features.input_pool.weight_scale == 1.5
    assert torch.equal(back.head.dense1.delay.integer_delay(), block.delay.integer_delay())


def test_a_zero_norm_mean_round_trips_with_its_norm(tmp_path):
    net = trained_scnn(CubaParams())
    net.head.dense2.neuron.running_mean.zero_()  # a silent layer's mean: no bias is written
    assert not snir.to_graph(net).nodes["dense2"].bias.any()
    back = snir.load(snir.export(net, tmp_path / "m.nir"))
    assert back.state_dict().keys() == net.state_dict().keys()
    for key, value in net.state_dict().items():
        assert torch.equal(back.state_dict()[key], value), key


def test_a_graph_without_snnstudy_metadata_loads_from_the_nir_fields(tmp_path):
    net = as_exact(trained_scnn(DECAYS))
    g = snir.to_graph(net)
    g.metadata = {"mode": "exact"}  # the dt default is the one export used
    for node in g.nodes.values():
        node.metadata = {}
    back = snir.from_graph(g)
    assert back.params.current_decay_int == net.params.current_decay_int
    assert back.params.threshold_int == net.params.threshold_int
    x = spikes_in()
    with torch.no_grad():
        assert torch.equal(back(x), net(x))


def test_edited_parameters_and_bad_graphs_fail_clearly(tmp_path):
    net = trained_scnn(CubaParams())
    g = snir.to_graph(net)
    g.nodes["conv1_lif"].v_threshold = g.nodes["conv1_lif"].v_threshold * 2
    with pytest.raises(ValueError, match="'conv1_lif'.*disagree"):
        snir.from_graph(g)
    g = snir.to_graph(net)
    del g.nodes["conv1_delay"]
    g.edges = [(a, "pool1" if b == "conv1_delay" else b) for a, b in g.edges if a != "conv1_delay"]
    with pytest.raises(ValueError, match="'conv1'.*CubaLIF and Delay"):
        snir.from_graph(g)
    expect_missing_and_foreign_named(tmp_path, snir.load, ".nir", b"not hdf5", "bad.nir.*not a readable NIR file")


def test_what_has_no_nir_form_is_refused():
    with pytest.raises(TypeError, match="no NIR form"):
        snir.to_graph(nn.Linear(3, 3))
    with pytest.raises(ValueError, match="infinite NIR time constant"):
        snir.to_graph(SCNN((2, 16, 16), 3, SMALL_TOPO, CubaParams(voltage_decay=0.0)))


# --- a second simulator: snnTorch ----------------------------------------------------------------


class OneStepDelay(nn.Module):
    """NIR Delay of one step (what every exported block ends with) for snnTorch's graph."""

    def __init__(self, node: nir.Delay):
        super().__init__()
        assert np.allclose(node.delay, snir.DEFAULT_DT)
        self.prev = None

    def forward(self, x):
        out = torch.zeros_like(x) if self.prev is None else self.prev
        self.prev = x
        return out


def snntorch_with_delays(graph):
    """snnTorch's own per-node conversion (what ``import_from_nir`` applies to every node) and
    nirtorch's executor, plus the Delay node that ``import_from_nir``'s node map lacks."""
    def convert(node):
        return import_nir._nir_to_snntorch_module(node, init_hidden=True)

    node_map = {t: convert for t in (nir.Affine, nir.Conv2d, nir.Flatten, nir.CubaLIF)}
    node_map[nir.Delay] = OneStepDelay
    return nirtorch.nir_to_torch(graph, node_map)


def run_snntorch(module, x):
    """Output spikes (N, K, T): one call per time step from zero state. NIR shapes are unbatched
    and snnTorch maps Flatten(0, -1) to torch's, so for a batch it is swapped for Flatten(1, -1)."""
    module.flatten = nn.Flatten(1, -1)
    for sub in module.modules():
        if isinstance(sub, snntorch.Synaptic):
            sub.reset_mem()
        if isinstance(sub, OneStepDelay):
            sub.prev = None
    with torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):  # snnTorch prints per node
        return torch.stack([module(x[..., t].float())[0] for t in range(x.shape[-1])], -1)


def class_patterns(n, gen, t=40):
    """Random spike trains with class-dependent rate maps (class c: a bright band at columns 5c)."""
    y = torch.randint(0, 3, (n,), generator=gen)
    rate = torch.full((n, 2, 16, 16), 0.02)
    for i, c in enumerate(y.tolist()):
        rate[i, c % 2, :, 5 * c:5 * c + 6] = 0.25
    return (torch.rand(n, 2, 16, 16, t, generator=gen) < rate[..., None]).to(torch.uint8), y


@pytest.fixture(scope="module")
def trained():
    """A small SCNN trained (60 Adam steps) on class_patterns; 80 held-out samples."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    net = SCNN((2, 16, 16), 3, SMALL_TOPO, CubaParams(), dropout=0.0)
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    loss_fn = SpikeRate(0.2, 0.03)
    net.train()
    for _ in range(60):
        x, y = class_patterns(16, gen)
        opt.zero_grad()
        loss_fn(net(x), y).backward()
        opt.step()
    x, y = class_patterns(80, torch.Generator().manual_seed(123))
    net.eval()
    with torch.no_grad():
        assert (predict(net(x)) == y).float().mean() >= 0.8  # it learned the task
    return net, x


def test_snntorch_runs_the_float_graph_to_the_same_spikes(trained):
    net, x = trained
    with torch.no_grad():
        ref = net(x)
    out = run_snntorch(snntorch_with_delays(snir.to_graph(net)), x)
    assert ref.sum() > 100 and torch.equal(out, ref)


def test_snntorch_with_current_memory_gives_the_same_spikes():
    torch.manual_seed(2)  # no norm, so no v_leak (which snnTorch's reader rejects)
    no_norm = SCNN((2, 16, 16), 5, SMALL_TOPO, CubaParams(current_decay=0.5, voltage_decay=0.2), norm=False).eval()
    x = spikes_in(n=6, t=40)
    with torch.no_grad():
        ref = no_norm(x)
    out = run_snntorch(snntorch_with_delays(snir.to_graph(no_norm)), x)
    assert ref.sum() > 20 and torch.equal(out, ref)


def test_snntorch_on_the_exact_graph_agrees_up_to_lavas_fixed_point_rounding(trained):
    """snnTorch computes in float32 without lava's truncations: >= 99% of the output spikes and
    >= 90% of the class decisions agree (measured: 99.7%, 100%)."""
    net, x = trained
    exact = as_exact(net)
    with torch.no_grad():
        ref = exact(x)
    out = run_snntorch(snntorch_with_delays(snir.to_graph(exact)), x)
    assert (out == ref).float().mean() >= 0.99
    assert (predict(out) == predict(ref)).float().mean() >= 0.9


def test_snntorch_import_from_nir_without_delays_keeps_the_class_decision(trained):
    """snnTorch's public reader has no Delay node: on the delay-free graph each layer sees its input
    a step earlier, so spikes differ; >= 90% of the class decisions agree (measured 95.0%)."""
    net, x = trained
    with torch.no_grad():
        ref = predict(net(x))
    with contextlib.redirect_stdout(io.StringIO()):
        module = import_nir.import_from_nir(snir.without_delays(snir.to_graph(net)))
    out = run_snntorch(module, x)
    assert out.sum() > 100
    assert (predict(out) == ref).float().mean() >= 0.9


def test_a_nir_file_declaring_a_huge_weight_is_refused_before_reading_it(tmp_path):
    """A 28000 x 28000 weight declared in a small file (3 GB as floats): refused, naming the file,
    before nir.read allocates it."""
    import h5py

    from snnstudy.model import nir as nir_model

    path = tmp_path / "bomb.nir"
    with h5py.File(path, "w") as f:
        f.create_dataset("node/nodes/fc/weight", shape=(28000, 28000), dtype="float32", chunks=(100, 100))
        f["node/nodes/fc/type"] = "Affine"
    assert path.stat().st_size < 100_000
    with pytest.raises(ValueError, match=r"bomb.nir: /node/nodes/fc/weight declares .* MiB"):
        nir_model.load(path)


# --- the fusion network: one graph, two inputs -----------------------------------------------


def _run_dag(graph, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    """A plain executor of a NIR graph with several inputs: per step, each node gets the sum of
    its predecessors' outputs (NIR's semantics), through snnTorch's own module for each node."""
    modules, preds = {}, {name: [] for name in graph.nodes}
    for a, b in graph.edges:
        preds[b].append(a)
    for name, node in graph.nodes.items():
        if isinstance(node, nir.Delay):
            modules[name] = OneStepDelay(node)
        elif isinstance(node, nir.Flatten):
            modules[name] = nn.Flatten(1, -1)  # NIR shapes are unbatched
        elif not isinstance(node, nir.Input | nir.Output):
            modules[name] = import_nir._nir_to_snntorch_module(node, init_hidden=True)
    order, seen = [], set()

    def visit(n):
        if n not in seen:
            seen.add(n)
            for p in preds[n]:
                visit(p)
            order.append(n)

    visit("output")
    outs = []
    with torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):
        for t in range(next(iter(inputs.values())).shape[-1]):
            vals = {}
            for n in order:
                if n in inputs:
                    vals[n] = inputs[n][..., t].float()
                    continue
                x = sum(vals[p] for p in preds[n])
                vals[n] = x if n == "output" else modules[n](x)
                if isinstance(vals[n], tuple):
                    vals[n] = vals[n][0]
            outs.append(vals["output"])
    return torch.stack(outs, -1)


def test_the_fusion_network_exports_one_graph_with_two_inputs_and_the_same_spikes(tmp_path):
    ev = trained_scnn(CubaParams(), in_shape=(2, 16, 16), seed=1)
    dp = trained_scnn(CubaParams(), in_shape=(1, 16, 16), seed=2)
    torch.manual_seed(3)
    fusion = FusionSCNN(ev, dp, 3, hidden=16, weight_scale=8.0)
    fusion.train()
    x_ev, x_dp = spikes_in(4, 30, seed=4), spikes_in(4, 30, seed=5, shape=(1, 16, 16))
    with torch.no_grad():
        for _ in range(3):
            fusion(x_ev, x_dp)
    fusion.eval()
    with torch.no_grad():
        ref = fusion(x_ev, x_dp)
    graph = snir.to_graph(fusion)
    inputs = [n for n, node in graph.nodes.items() if isinstance(node, nir.Input)]
    assert sorted(inputs) == ["depth_input", "event_input"]
    assert {a for a, b in graph.edges if b == "dense1_lif"} == {"dense1_event", "dense1_depth"}
    w = fusion.head.dense1.effective_weight().detach().numpy()
    fe = fusion.event_feature_size
    assert np.array_equal(graph.nodes["dense1_event"].weight, w[:, :fe])
    assert np.array_equal(graph.nodes["dense1_depth"].weight, w[:, fe:])
    # each extractor's chain is that SCNN's own export, node for node
    single = snir.to_graph(ev)
    for name, node in single.nodes.items():
        if name.startswith(("input_pool", "conv", "pool")) and hasattr(node, "weight"):
            assert np.array_equal(graph.nodes[f"event_{name}"].weight, node.weight), name
    out = _run_dag(graph, {"event_input": x_ev, "depth_input": x_dp})
    assert ref.sum() > 20 and torch.equal(out, ref), (ref.sum(), out.sum())
    path = snir.export(fusion, tmp_path / "fusion.nir")  # and it writes and reads back as NIR
    assert sorted(n for n, node in nir.read(path).nodes.items() if isinstance(node, nir.Input)) == sorted(inputs)


# --- untrusted graphs: each malformed value is one line naming the file (or graph) and the node ----


def _scaled(key, factor):
    def edit(f):
        value = f[key][()] * factor
        del f[key]
        f[key] = value
    return edit


def _huge_v_leak(f):
    del f["node/nodes/conv1_lif/metadata"]  # no snnstudy metadata: the NIR fields alone decide
    replace_dataset("node/nodes/conv1_lif/v_leak", np.full((4, 8, 8), 1e300))(f)


LIF, META = "node/nodes/conv1_lif", "node/metadata"
BAD_NIR = {
    "tau_syn_zero": (_scaled(f"{LIF}/tau_syn", 0.0), r"node 'conv1_lif': tau_syn = 0.0 and tau_mem = .* must be > 0"),
    "dt_text": (replace_dataset(f"{META}/dt", b"abc"), r"metadata dt must be real numbers"),
    "dt_zero": (replace_dataset(f"{META}/dt", 0.0), r"metadata dt must be > 0"),
    "tau_grad_inf": (replace_dataset(f"{META}/tau_grad", np.inf), r"metadata tau_grad holds NaN or infinite values"),
    "decay_metadata_vector": (replace_dataset(f"{LIF}/metadata/current_decay", np.ones(2)),
                              r"node 'conv1_lif': metadata current_decay must be one number"),
    "decay_metadata_out_of_range": (replace_dataset(f"{LIF}/metadata/current_decay", 7.0),
                                    r"node 'conv1_lif': current_decay must be in \[0, 1\]"),
    "v_threshold_negative": (_scaled(f"{LIF}/v_threshold", -1.0), r"node 'conv1_lif': threshold must be > 0"),
    "delay_text": (replace_dataset("node/nodes/conv1_delay/delay", np.full((4, 8, 8), b"x")),
                   r"node 'conv1_delay': delay must be real numbers"),
    "weight_nan": (_scaled("node/nodes/conv1/weight", np.nan), r"node 'conv1': weight holds NaN or infinite values"),
    "bias_wrong_length": (replace_dataset("node/nodes/conv1/bias", np.ones(5, np.float32)), r"node 'conv1': bias must be \(4,\)"),
    "v_leak_beyond_float32": (_huge_v_leak, r"node 'conv1': values too large for torch.float32"),
}


@pytest.mark.parametrize("case", sorted(BAD_NIR))
def test_a_malformed_nir_file_fails_in_one_line_naming_the_file_and_the_node(tmp_path, case):
    edit, message = BAD_NIR[case]
    path = snir.export(trained_scnn(CubaParams()), tmp_path / f"{case}.nir")
    expect_one_line_error_after_edit(path, edit, snir.load, message)


def _sum_pool(k):
    return lambda g: g.nodes.__setitem__("input_pool", nir.SumPool2d(np.array([k, k]), np.array([k, k]),
                                                                     np.array([0, 0])))


BAD_GRAPHS = {
    "v_leak_scalar": (lambda g: setattr(g.nodes["conv1_lif"], "v_leak", np.float64(0.5)),
                      r"node 'conv1_lif': v_leak must be per neuron"),
    "edge_to_nowhere": (lambda g: g.edges.append(("output", "ghost")), r"edge \('output', 'ghost'\) names a node"),
    "sum_pool_1": (_sum_pool(1), r"node 'input_pool': kernel_size must be in \[2, "),
    "groups_vector": (lambda g: setattr(g.nodes["conv1"], "groups", np.array([1, 1])),
                      r"node 'conv1': groups must be one integer"),
}


@pytest.mark.parametrize("case", sorted(BAD_GRAPHS))
def test_a_malformed_graph_fails_in_one_line_naming_the_node(case):
    edit, message = BAD_GRAPHS[case]
    graph = snir.to_graph(trained_scnn(CubaParams()))
    edit(graph)
    with pytest.raises(ValueError, match=rf"^G: {message}") as info:
        snir.from_graph(graph, "G")
    assert "\n" not in str(info.value)


def test_a_declared_input_too_large_for_the_weights_is_refused_before_the_network_is_built(monkeypatch):
    """The input shape sizes every layer: a graph declaring a 2 x 4096 x 4096 input (dense1 of
    16 x 6291456, 400 MB, for these weights of 16 x 96) is refused on the weights' shapes, no SCNN built."""
    from snnstudy.model import nir_load

    graph = snir.to_graph(trained_scnn(CubaParams()))
    graph.nodes["input"].input_type["input"] = np.array([2, 4096, 4096])

    def no_build(*args, **kwargs):
        raise AssertionError("SCNN built from the declared input")

    monkeypatch.setattr(nir_load, "SCNN", no_build)
    with pytest.raises(ValueError, match=r"node 'dense1': weight shape \(16, 96\) does not fit the layer before "
                                         r"\(expected \(16, 6291456\)\)"):
        snir.from_graph(graph)
