"""Streaming inference: chunks give exactly the spikes of one pass; per-chunk latency."""

import pytest
import torch
from conftest import SMALL_TOPO, trained_scnn

from snnstudy.model import SCNN, CubaParams
from snnstudy.model.event import as_exact
from snnstudy.model.stream import StreamingSCNN

TOPO = SMALL_TOPO
CHUNKINGS = [[1, 9, 0, 30, 20], [0, 25, 25, 10], [7] * 8 + [4]]  # empty chunks included


def make_net(params: CubaParams) -> SCNN:
    return trained_scnn(params, TOPO)


def sample(n=2, t=60, seed=3):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 2, 16, 16, t, generator=gen) < 0.12).to(torch.uint8)


def feed_in(stream, x, sizes):
    stream.reset(x.shape[0])
    outs, a = [], 0
    for size in sizes:
        outs.append(stream.feed(x[..., a : a + size]))
        a += size
    assert a == x.shape[-1]
    return torch.cat(outs, -1)


@pytest.mark.parametrize("native", ["1", "0"])
@pytest.mark.parametrize("current_decay", [1.0, 0.6])
def test_float_dense_stream_equals_one_pass(monkeypatch, native, current_decay):
    from snnstudy.model import native as native_mod

    monkeypatch.setattr(native_mod, "_TRIED", native == "0" or native_mod._TRIED)
    if native == "0":
        monkeypatch.setattr(native_mod, "_LIB", None)
    net = make_net(CubaParams(current_decay=current_decay))
    x = sample()
    with torch.no_grad():
        whole = net(x)
    assert whole.sum() > 20
    stream = StreamingSCNN(net)
    assert stream.engine == "dense"
    for sizes in CHUNKINGS:
        assert torch.equal(feed_in(stream, x, sizes), whole)


@pytest.mark.parametrize("current_decay", [1.0, 0.6])
def test_exact_event_stream_equals_one_dense_pass(current_decay):
    net = as_exact(make_net(CubaParams(current_decay=current_decay))).eval()
    x = sample()
    with torch.no_grad():
        whole = net(x)
    assert whole.sum() > 20
    stream = StreamingSCNN(net, threads=2)
    assert stream.engine == "event"
    for sizes in CHUNKINGS:
        assert torch.equal(feed_in(stream, x, sizes), whole)
    assert torch.equal(stream.run(x, 13), whole)


def test_latency_report_per_chunk():
    net = make_net(CubaParams())
    stream = StreamingSCNN(net, engine="event", dt_ms=10.0)
    x = sample(n=1, t=40)
    stream.run(x, 10)
    rep = stream.latency_report()
    assert rep["chunks"] == 4 and len(rep["chunk_ms"]) == 4 and rep["steps"] == 40
    assert all(v > 0 for v in rep["chunk_ms"])
    assert rep["median_chunk_ms"] <= rep["p95_chunk_ms"] <= rep["max_chunk_ms"]
    assert rep["realtime_factor"] == pytest.approx(400.0 / sum(stream.latencies_ms))
    stream.reset()
    assert stream.latency_report() == {"chunks": 0}


def test_stream_rejects_misuse():
    net = make_net(CubaParams())
    stream = StreamingSCNN(net)
    stream.feed(sample(n=2, t=5))
    with pytest.raises(ValueError, match="batch changed"):
        stream.feed(sample(n=1, t=5))
    with pytest.raises(ValueError, match="engine"):
        StreamingSCNN(net, engine="gpu")
    with pytest.raises(ValueError, match="event engine"):
        StreamingSCNN(as_exact(net), engine="dense")


def test_event_packets_stream_the_dense_chunks_spikes():
    """StreamingSCNN.feed_events: packets of (x, y, t, p) records, each the next chunk's steps,
    give the spikes of the dense chunks of the same events, and each packet's latency."""
    import numpy as np

    from snnstudy.data.types import EVENT_DTYPE
    from snnstudy.encoding import events_to_spikes
    from snnstudy.model import SCNN, CubaParams
    from snnstudy.model.stream import StreamingSCNN

    torch.manual_seed(6)
    net = SCNN((2, 16, 16), 3, {"input_pool": 2, "conv1": {"channels": 4, "kernel": 3}, "pool1": 2,
                                "conv2": {"channels": 8, "kernel": 3}, "pool2": 1, "dense": 12, "weight_scale": 6.0},
               CubaParams(mode="exact", threshold=0.5), dropout=0.0).eval()
    steps, dt_ms = 48, 2.0
    rng = np.random.default_rng(0)
    n = 2 * 16 * 16 * steps // 5
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, 16, n), rng.integers(0, 16, n), rng.integers(0, 2, n)
    ev["t"] = np.sort(rng.integers(0, int(steps * dt_ms * 1000), n))
    dense = torch.from_numpy(events_to_spikes(ev, (16, 16), (16, 16), dt_ms, steps * dt_ms)).to(torch.uint8)[None]
    stream = StreamingSCNN(net, dt_ms=dt_ms)
    ref = stream.run(dense, 16)
    stream.reset(1)
    outs = []
    for a in range(0, steps, 16):
        lo, hi = a * dt_ms * 1000, (a + 16) * dt_ms * 1000
        outs.append(stream.feed_events(ev[(ev["t"] >= lo) & (ev["t"] < hi)], 16))
    assert ref.sum() > 0 and torch.equal(torch.cat(outs, dim=-1), ref)
    assert stream.latency_report()["chunks"] == 3
