"""Event-driven inference: same spikes as the dense exact-mode path, spike for spike."""

import pytest
import torch
from conftest import SMALL_TOPO, trained_scnn

from snnstudy.model import SCNN, CubaParams
from snnstudy.model.event import EventSCNN, as_exact, native_available

TOPO = SMALL_TOPO
BACKENDS = ["torch"] + (["native"] if native_available() else [])


def trained_net(params: CubaParams, topo=TOPO, in_shape=(2, 16, 16), seed=0) -> SCNN:
    return trained_scnn(params, topo, in_shape, seed)


def spikes(n, t, shape=(2, 16, 16), density=0.12, counts=False, seed=1):
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, *shape, t, generator=gen) < density).to(torch.uint8)
    if counts:
        x = x * torch.randint(1, 4, x.shape, generator=gen, dtype=torch.uint8)
    return x


def dense_exact(net, x):
    with torch.no_grad():
        return as_exact(net).eval()(x)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("current_decay,voltage_decay", [(1.0, 0.3), (0.5, 0.1), (0.25, 0.0)])
def test_event_matches_dense_exact_spike_for_spike(backend, current_decay, voltage_decay):
    net = trained_net(CubaParams(current_decay=current_decay, voltage_decay=voltage_decay))
    assert bool((net.head.dense1.neuron.running_mean != 0).any())
    x = spikes(3, 50, counts=True)
    ref = dense_exact(net, x)
    assert ref.sum() > 20  # not a silent network
    eng = EventSCNN(net, threads=2, backend=backend)
    out = eng(x)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    assert torch.equal(out, ref)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("threads,batch", [(1, 2), (2, 1), (3, 1), (2, 4)])
def test_event_threads_and_pipeline_give_identical_spikes(backend, threads, batch):
    net = trained_net(CubaParams(mode="exact"))
    x = spikes(batch, 40)
    out = EventSCNN(net, threads=threads, backend=backend)(x)
    assert torch.equal(out, dense_exact(net, x))


@pytest.mark.parametrize("backend", BACKENDS)
def test_event_no_pools_padding_zero_and_flat_first_layer_order(backend):
    topo = {"conv1": {"channels": 3, "kernel": 3, "padding": 0}, "conv2": {"channels": 4, "kernel": 2},
            "dense": 8, "weight_scale": 6.0}
    net = trained_net(CubaParams(), topo=topo, in_shape=(2, 7, 9))
    x = spikes(2, 35, shape=(2, 7, 9), density=0.3)
    ref = dense_exact(net, x)
    assert ref.sum() > 0
    assert torch.equal(EventSCNN(net, backend=backend)(x), ref)


@pytest.mark.parametrize("backend", BACKENDS)
def test_event_state_persists_across_feeds_and_resets(backend):
    net = trained_net(CubaParams())
    x = spikes(2, 60)
    eng = EventSCNN(net, backend=backend)
    whole = eng(x)
    parts = [eng(x[..., :7])] + [eng.feed(x[..., a:b]) for a, b in ((7, 8), (8, 31), (31, 60))]
    assert torch.equal(torch.cat(parts, -1), whole)
    assert eng.steps_done == 60
    assert torch.equal(eng(x), whole)  # __call__ resets
    empty = eng(x[..., :0])  # zero steps: an empty output, the state untouched
    assert empty.shape == (2, 5, 0) and eng.steps_done == 0
    assert torch.equal(torch.cat([eng.feed(x[..., :13]), eng.feed(x[..., 13:13]), eng.feed(x[..., 13:])], -1), whole)
    assert torch.equal(eng(x), whole)
    counts = eng.spike_counts()
    # the last layer also counts the spikes of the final step, which the 1-step delay holds back
    assert len(counts) == 6 and int(whole.sum()) <= counts[-1] <= int(whole.sum()) + 2 * 5
    with pytest.raises(ValueError, match="batch changed"):
        eng.feed(x[:1, ..., :5])


def test_event_backends_agree_and_count_spikes():
    if not native_available():
        pytest.skip("no C compiler")
    net = trained_net(CubaParams(current_decay=0.7))
    x = spikes(2, 45, counts=True)
    a, b = EventSCNN(net, backend="native"), EventSCNN(net, backend="torch")
    assert torch.equal(a(x), b(x))
    assert a.spike_counts() == b.spike_counts()
    assert all(c > 0 for c in a.spike_counts()[:-1])


def test_event_rejects_bad_input():
    net = trained_net(CubaParams())
    eng = EventSCNN(net, backend="torch")
    with pytest.raises(ValueError, match="expected input"):
        eng(torch.zeros(1, 2, 8, 8, 5))
    with pytest.raises(ValueError, match="integer spike counts"):
        eng(torch.full((1, 2, 16, 16, 3), 0.5))
    with pytest.raises(ValueError, match="backend"):
        EventSCNN(net, backend="gpu")


WIDE_TOPO = {"input_pool": 2, "conv1": {"channels": 16, "kernel": 5, "padding": 2}, "pool1": 2,
             "conv2": {"channels": 32, "kernel": 3, "padding": 1}, "pool2": 2, "dense": 48, "weight_scale": 4.0}
# tap rows of 40 and 112 int16 lanes: the C engine's 2- and 4-vector conv rows (WIDE_TOPO: 3 and 3)
WIDE_TOPO_2 = {"input_pool": 2, "conv1": {"channels": 8, "kernel": 5, "padding": 2}, "pool1": 1,
               "conv2": {"channels": 16, "kernel": 7, "padding": 3}, "pool2": 2, "dense": 40, "weight_scale": 4.0}
# a dense layer of 600: the C engine's register runs of 16, 2 and 1 vectors (int16) or 16, 16, 4, 2 (int32)
WIDE_DENSE_TOPO = {**SMALL_TOPO, "dense": 600}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("narrow", [True, False])
@pytest.mark.parametrize("topo", [WIDE_TOPO, WIDE_TOPO_2, WIDE_DENSE_TOPO], ids=["rows3", "rows2-4", "dense600"])
def test_event_full_vector_rows_and_both_accumulator_widths(backend, narrow, topo, monkeypatch):
    """Channel counts of 16 and 32 run the full-width vector rows (the small nets only reach the
    tails); with the int16 accumulators refused, every layer accumulates in int32."""
    import snnstudy.model.event as event

    if not narrow:
        monkeypatch.setattr(event, "_input_bound", lambda layer: 2**15)
    net = trained_net(CubaParams(threshold=0.6), topo=topo, in_shape=(2, 24, 32))  # 32 pool outputs a row
    x = spikes(2, 70, shape=(2, 24, 32), density=0.2, counts=True)
    ref = dense_exact(net, x)
    eng = EventSCNN(net, threads=2, backend=backend)
    out = eng(x)
    assert ref.sum() > 10 and all(c > 0 for c in eng.spike_counts()[:-1])
    assert torch.equal(out, ref)


def test_event_engine_generic_update_path_matches(monkeypatch):
    """SNNSTUDY_ISA=baseline forces the portable loops (no AVX-512 intrinsics); the same spikes."""
    import subprocess
    import sys

    code = ("import torch; from snnstudy.model import SCNN, CubaParams, EventSCNN, as_exact;"
            "torch.manual_seed(1);"
            "net = SCNN((2, 16, 16), 3, {'input_pool': 2, 'conv1': {'channels': 4, 'kernel': 3}, 'pool1': 2,"
            " 'conv2': {'channels': 8, 'kernel': 3}, 'pool2': 2, 'dense': 12, 'weight_scale': 6.0},"
            " CubaParams(threshold=0.5), dropout=0.0).eval();"
            "x = (torch.rand(2, 2, 16, 16, 40) < 0.2).to(torch.uint8);"
            "out = EventSCNN(net)(x); ref = as_exact(net)(x);"
            "assert out.sum() > 0 and torch.equal(out, ref), 'mismatch';"
            "import snnstudy.model.event as ev; ev._input_bound = lambda layer: 2**15;"  # int32 accumulators
            "assert torch.equal(EventSCNN(net)(x), ref), 'mismatch (int32)';"
            "net = SCNN((2, 24, 20), 3, {'input_pool': 2, 'conv1': {'channels': 16, 'kernel': 5, 'padding': 2},"
            " 'pool1': 2, 'conv2': {'channels': 32, 'kernel': 3, 'padding': 1}, 'pool2': 2, 'dense': 48,"
            " 'weight_scale': 4.0}, CubaParams(threshold=0.6), dropout=0.0).eval();"
            "x = (torch.rand(2, 2, 24, 20, 30) < 0.2).to(torch.uint8);"
            "assert torch.equal(EventSCNN(net)(x), as_exact(net)(x)), 'mismatch (wide)'; print('ok')")
    env = {**__import__("os").environ, "SNNSTUDY_ISA": "baseline"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("threads,batch", [(2, 1), (1, 2)])
def test_event_layer0_ahead_odd_rows_counts_and_chunks(backend, threads, batch):
    """Layer 0 (the input sum pool) runs a whole call ahead of the others: rows of 28 neurons
    (bitmap tiles that straddle words and no word-aligned split between threads), a step count
    that is no multiple of the 32-step blocks, counts above 1, current memory, fed in chunks."""
    net = trained_net(CubaParams(current_decay=0.5, voltage_decay=0.2), in_shape=(2, 20, 28))
    x = spikes(batch, 45, shape=(2, 20, 28), density=0.15, counts=True)
    ref = dense_exact(net, x)
    eng = EventSCNN(net, threads=threads, backend=backend)
    whole = eng(x)
    assert ref.sum() > 10 and torch.equal(whole, ref)
    first = eng.spike_counts()[0]
    parts = [eng(x[..., :13]), eng.feed(x[..., 13:14]), eng.feed(x[..., 14:])]
    assert torch.equal(torch.cat(parts, -1), ref)
    assert eng.spike_counts()[0] == first > 0


def test_event_pipeline_rebalances_at_measured_rates():
    """reset() re-cuts the pipeline stages at the spike rates of the run just ended (here a dense
    input makes the first conv far busier than the default rate assumes); spikes stay exact."""
    if not native_available():
        pytest.skip("no C compiler")
    net = trained_net(CubaParams(threshold=0.6), topo=WIDE_TOPO, in_shape=(2, 24, 32))
    x = spikes(1, 40, shape=(2, 24, 32), density=0.5)
    ref = dense_exact(net, x)
    eng = EventSCNN(net, threads=2, backend="native")
    assert eng.measured_rates() is None
    default = list(eng._stage)
    assert torch.equal(eng(x), ref)
    rates = eng.measured_rates()
    assert rates[0] == EventSCNN.DEFAULT_RATE and all(0 < r < 1 for r in rates[1:])
    costs = [layer.cost(rate, eng._isa()) for layer, rate in zip(eng.layers, rates, strict=True)]
    best = min(max(sum(costs[:j]), sum(costs[j:])) for j in range(1, len(costs)))
    out = eng(x)  # resets: re-balanced
    cut = eng._stage.index(1)
    assert eng._stage != default and max(sum(costs[:cut]), sum(costs[cut:])) == best
    assert eng._ring[cut - 1] == EventSCNN.RING
    assert torch.equal(out, ref)
    assert torch.equal(torch.cat([eng(x[..., :17]), eng.feed(x[..., 17:])], -1), ref)


def test_synops_count_every_nonzero_input_times_the_synapses_it_drives():
    """Against a brute-force count: a conv's operations are, for every output neuron, the nonzero
    inputs in its receptive field (a 'conv' of the input's nonzero mask with ones); a dense
    layer's, out_features per nonzero input; a sum pool's, one per nonzero input in a window."""
    import torch.nn.functional as F

    from snnstudy.model import synops
    from snnstudy.model.blocks import Pool

    torch.manual_seed(4)
    net = SCNN((2, 22, 18), 3, {"input_pool": 2, "conv1": {"channels": 5, "kernel": 3, "padding": 1}, "pool1": 2,
                                "conv2": {"channels": 7, "kernel": 3}, "pool2": 1, "dense": 12, "weight_scale": 6.0},
               CubaParams(threshold=0.5), dropout=0.0).eval()
    x = ((torch.rand(2, 2, 22, 18, 25) < 0.3).to(torch.uint8) * torch.randint(1, 3, (2, 2, 22, 18, 25),
                                                                            dtype=torch.uint8))
    ops = synops.count(net, x)
    exact = as_exact(net).eval()
    expected, out = {}, x
    with torch.no_grad():
        for i, (name, block) in enumerate([*exact.features.named_children(), *exact.head.named_children()]):
            if name == "flatten":
                out = block(out)
                continue
            mask = (out != 0).to(torch.float64)
            if name.startswith("conv"):
                m = mask.permute(0, 4, 1, 2, 3).flatten(0, 1)  # (N T, C, H, W)
                ones = torch.ones(block.out_channels, m.shape[1], block.kernel, block.kernel, dtype=torch.float64)
                expected[name] = F.conv2d(m, ones, padding=block.padding).sum().item() / x.shape[0]
            elif name.startswith("dense"):
                expected[name] = block.out_features * mask.sum().item() / x.shape[0]
            else:
                k = block.kernel
                h, w = mask.shape[2] // k * k, mask.shape[3] // k * k
                expected[name] = mask[:, :, :h, :w].sum().item() / x.shape[0]
            if i == 0 and isinstance(block, Pool):
                out = block.activate(block.synapse_raw(out, torch.float32))
            else:
                out = block(out.to(torch.float32))
    assert set(ops.layers) == set(expected) and all(v > 0 for v in expected.values())
    for name, value in expected.items():
        assert ops.layers[name] == pytest.approx(value), name
    assert ops.total == pytest.approx(sum(expected.values()))
    assert ops.input_events == pytest.approx(float(x.sum()) / 2)
    engine = EventSCNN(net)
    engine(x)
    steps = x.shape[-1]
    for (name, rate), spikes, layer in zip(ops.rates.items(), engine.spike_counts(), engine.layers, strict=True):
        # the dense blocks delay their output by a step: the last step's spikes are not in it
        assert 0.85 * spikes <= rate * layer.n_out * steps * x.shape[0] <= spikes, name


def _event_list(n_in_shape, steps, dt_us, density, seed=0, sensor=None):
    import numpy as np

    from snnstudy.data.types import EVENT_DTYPE

    c, h, w = n_in_shape
    sw, sh = sensor or (w, h)
    rng = np.random.default_rng(seed)
    n = int(c * sh * sw * steps * density)
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"], ev["y"] = rng.integers(0, sw, n), rng.integers(0, sh, n)
    ev["t"] = np.sort(rng.integers(-dt_us, (steps + 2) * dt_us, n))  # some before and after the window
    ev["p"] = rng.integers(0, 2, n)
    return ev


@pytest.mark.parametrize("accumulate", ["binary", "count"])
@pytest.mark.parametrize("input_pool", [2, 1], ids=["pool-ahead", "csr"])
@pytest.mark.parametrize("threads", [1, 2])
def test_an_event_list_gives_the_dense_inputs_spikes(accumulate, input_pool, threads):
    """EventSCNN.run_events bins (x, y, t, p) records on the fly (scaled from a larger sensor)
    and gives exactly the spikes, and layer spike counts, of the dense tensor the encoder makes."""
    import numpy as np

    from snnstudy.data.types import EVENT_DTYPE
    from snnstudy.encoding import events_to_spikes

    torch.manual_seed(2)
    net = SCNN((2, 24, 20), 4, {"input_pool": input_pool, "conv1": {"channels": 6, "kernel": 3, "padding": 1},
                                "pool1": 2, "conv2": {"channels": 8, "kernel": 3}, "pool2": 1, "dense": 16,
                                "weight_scale": 6.0}, CubaParams(threshold=0.5), dropout=0.0).eval()
    steps, dt_us, sensor = 40, 500, (40, 48)
    ev = _event_list((2, 24, 20), steps, dt_us, 0.15, sensor=sensor)
    dense = events_to_spikes(ev, sensor, (20, 24), dt_us / 1000, steps * dt_us / 1000, 0, accumulate)
    x = torch.from_numpy(np.minimum(dense, 255)).to(torch.uint8)[None]
    engine = EventSCNN(net, threads=threads)
    ref = engine(x)
    ref_counts = engine.spike_counts()
    out = engine.run_events(ev, steps, dt_us, sensor_size=sensor, accumulate=accumulate)
    assert ref.sum() > 0 and torch.equal(out, ref)
    assert engine.spike_counts() == ref_counts
    shuffled = ev[np.random.default_rng(1).permutation(ev.size)]  # unsorted: sorted first
    assert torch.equal(engine.run_events(shuffled, steps, dt_us, sensor_size=sensor, accumulate=accumulate), ref)
    for layout in (np.dtype(EVENT_DTYPE.descr, align=True), np.dtype([("t", "<i8"), ("p", "u1"), ("y", "<u2"), ("x", "<u2")])):
        other = np.empty(ev.size, layout)  # read in place at its own offsets (not the packed layout's)
        for k in ("x", "y", "t", "p"):
            other[k] = ev[k]
        assert torch.equal(engine.run_events(other, steps, dt_us, sensor_size=sensor, accumulate=accumulate), ref)
    as_arrays = {"t_us": ev["t"], "x": ev["x"], "y": ev["y"], "p": ev["p"]}
    assert torch.equal(engine.run_events(as_arrays, steps, dt_us, sensor_size=sensor, accumulate=accumulate), ref)
    torch_engine = EventSCNN(net, backend="torch")
    assert torch.equal(torch_engine.run_events(ev, steps, dt_us, sensor_size=sensor, accumulate=accumulate), ref)


def test_event_packets_stream_like_one_list():
    """feed_events carries the state: packets of a stream, each given its window, give the
    spikes of the whole list at once."""
    torch.manual_seed(3)
    net = SCNN((2, 16, 16), 3, {"input_pool": 2, "conv1": {"channels": 4, "kernel": 3}, "pool1": 2,
                                "conv2": {"channels": 8, "kernel": 3}, "pool2": 1, "dense": 12, "weight_scale": 6.0},
               CubaParams(threshold=0.5), dropout=0.0).eval()
    steps, dt_us = 60, 1000
    ev = _event_list((2, 16, 16), steps, dt_us, 0.2, seed=4)
    engine = EventSCNN(net)
    whole = engine.run_events(ev, steps, dt_us)
    engine.reset(1)
    parts = []
    for a in range(0, steps, 25):
        n = min(25, steps - a)
        lo, hi = a * dt_us, (a + n) * dt_us
        packet = ev[(ev["t"] >= lo) & (ev["t"] < hi)]
        parts.append(engine.feed_events(packet, n, dt_us, t0_us=lo))
    assert whole.sum() > 0 and torch.equal(torch.cat(parts, dim=-1), whole)


def test_a_bad_event_list_is_refused_in_one_line():
    import numpy as np

    torch.manual_seed(0)
    net = SCNN((2, 16, 16), 3, SMALL_TOPO, CubaParams(threshold=0.5), dropout=0.0).eval()
    engine = EventSCNN(net)
    ev = _event_list((2, 16, 16), 10, 1000, 0.1)
    ev["x"][3] = 16
    with pytest.raises(ValueError, match=r"outside the sensor: x must be < 16"):
        engine.run_events(ev, 10, 1000)
    with pytest.raises(ValueError, match="lack field"):
        engine.run_events({"x": np.zeros(3), "y": np.zeros(3), "p": np.zeros(3)}, 10, 1000)
    with pytest.raises(ValueError, match="dt_us >= 1"):
        engine.run_events(ev, 10, 0)
