"""Lava netx (.net) export: the documented layout, and a round trip that gives the same spikes."""

import os
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import (
    SMALL_TOPO,
    expect_missing_and_foreign_named,
    expect_one_line_error_after_edit,
    replace_dataset,
    trained_scnn,
)

from snnstudy.model import CubaParams, FusionSCNN, netx
from snnstudy.model.blocks import quantize_8bit
from snnstudy.model.event import EventSCNN, as_exact

TINY = Path(__file__).parent / "data" / "lava_netx_tiny.net"
TOPO = SMALL_TOPO


def tree(path) -> dict:
    """{dataset path: (dtype str, shape, value, string info)} of an HDF5 file."""
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            t = obj.id.get_type()
            info = (t.is_variable_str(), t.get_cset()) if isinstance(t, h5py.h5t.TypeStringID) else None
            out[name] = (obj.dtype.str if obj.dtype.kind != "O" else "O", obj.shape, obj[()], info)

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return out


PARAMS = CubaParams(current_decay=0.75, voltage_decay=0.2)


def make_net(params=PARAMS, topo=TOPO, in_shape=(2, 16, 16)):
    return trained_scnn(params, topo, in_shape)


def test_reference_file_round_trips_to_an_identical_tree(tmp_path):
    """Load lava-dl's own export, export it again: every dataset, dtype, shape, value and string
    type as lava wrote them."""
    net = netx.load(TINY)
    out = netx.export(net, tmp_path / "again.net")
    ref, mine = tree(TINY), tree(out)
    assert sorted(mine) == sorted(ref)
    for key, (dtype, shape, value, info) in ref.items():
        m_dtype, m_shape, m_value, m_info = mine[key]
        assert (m_dtype, m_shape, m_info) == (dtype, shape, info), key
        assert np.array_equal(np.asarray(m_value), np.asarray(value)), key
    assert [type(b).__name__ for b in [*net.features, *net.head]] == \
        ["Pool", "Conv", "Pool", "Flatten", "Dense", "Dense"]
    assert net.head[0].delay is not None  # the delay=True dense block


def test_export_layout_of_an_scnn(tmp_path):
    net = make_net()
    path = netx.export(net, tmp_path / "m.net")
    with h5py.File(path, "r") as f:
        types = [f[f"layer/{i}/type"][0].decode() for i in range(len(f["layer"]))]
        assert types == ["input", "pool", "conv", "pool", "conv", "flatten", "dense", "dense"]
        assert list(f["layer/0/shape"][()]) == [2, 16, 16]
        conv = f["layer/2"]
        w = quantize_8bit(net.features.conv1.weight.detach().double()) * 64
        assert conv["weight"].dtype == np.float32
        assert np.array_equal(conv["weight"][()], w.float().numpy())
        assert np.all(conv["weight"][()] % 2 == 0)
        bias = -quantize_8bit(net.features.conv1.neuron.running_mean.double()) * 64
        assert np.array_equal(conv["bias"][()], bias.float().numpy()) and np.any(conv["bias"][()] != 0)
        assert list(conv["shape"][()]) == [4, 8, 8] and int(conv["inChannels"][()]) == 2
        assert list(conv["padding"][()]) == [1, 1] and list(conv["kernelSize"][()]) == [3, 3]
        assert list(f["layer/1/weight"][()].flatten()) == [64.0] * 4
        assert list(f["layer/5/shape"][()]) == [6 * 4 * 4, 1, 1]
        dense = f["layer/7"]
        assert list(dense["shape"][()]) == [5] and dense["weight"].shape == (5, 16)
        n = dense["neuron"]
        assert (int(n["iDecay"][()]), int(n["vDecay"][()]), int(n["vThMant"][()])) == (3072, 819, 80)
        assert n["type"][()] == b"CUBA" and not bool(n["gradedSpike"][()]) and int(n["refDelay"][()]) == 1
        assert "pool" not in f["layer/6"]["type"][0].decode()


@pytest.mark.parametrize("mode", ["float", "exact"])
def test_round_trip_gives_the_same_spikes(tmp_path, mode):
    net = make_net(CubaParams(current_decay=0.75, voltage_decay=0.2, mode=mode))
    loaded = netx.load(netx.export(net, tmp_path / "m.net"))
    assert loaded.params.exact and not loaded.training
    x = (torch.rand(2, 2, 16, 16, 50, generator=torch.Generator().manual_seed(4)) < 0.12).to(torch.uint8)
    with torch.no_grad():
        ref = as_exact(net).eval()(x)
        out = loaded(x)
    assert ref.sum() > 20
    assert torch.equal(out, ref)
    assert torch.equal(EventSCNN(loaded)(x), ref)


def test_pool_free_network_exports_without_pool_layers(tmp_path):
    topo = {"conv1": {"channels": 3, "kernel": 3}, "conv2": {"channels": 4, "kernel": 3}, "dense": 8}
    net = make_net(topo=topo, in_shape=(1, 6, 6))
    path = netx.export(net, tmp_path / "nopool.net")
    with h5py.File(path, "r") as f:
        types = [f[f"layer/{i}/type"][0].decode() for i in range(len(f["layer"]))]
    assert types == ["input", "conv", "conv", "flatten", "dense", "dense"]
    x = (torch.rand(1, 1, 6, 6, 30) < 0.3).to(torch.uint8)
    with torch.no_grad():
        assert torch.equal(netx.load(path)(x), as_exact(net).eval()(x))


def test_export_refuses_fusion():
    a, b = make_net(), make_net()
    fusion = FusionSCNN(a, b, 5, hidden=8)
    assert not netx.exportable(fusion) and netx.exportable(a)
    with pytest.raises(TypeError, match="no netx form"):
        netx.export(fusion, "unused.net")


# Lava's own netx reader, run in a Python that has it (``bash .ci/lava.sh`` builds one; CI does).
# lava-nc 0.10 cannot be imported on Python 3.11 as shipped: one class uses dataclass instances as
# field defaults, which 3.11 rejects unless they are hashable. The script makes that one class
# hashable before Lava is imported, and stubs cv2/torchvision, which lava-dl's slayer package
# imports for object detection (netx never calls them). Lava's files are not touched.
LAVA_PYTHON = os.environ.get("SNNSTUDY_LAVA_PYTHON", "")
LAVA_READER = r"""
import dataclasses, json, sys, types
_dataclass = dataclasses.dataclass
def _hashable_byte_encoder(cls=None, /, **kw):
    def wrap(c):
        return _dataclass(c, **({**kw, "unsafe_hash": True} if c.__name__ == "ByteEncoder" else kw))
    return wrap if cls is None else wrap(cls)
dataclasses.dataclass = _hashable_byte_encoder
for name in ("cv2", "torchvision", "torchvision.ops", "torchvision.transforms"):
    sys.modules[name] = types.ModuleType(name)
import numpy as np
from lava.lib.dl import netx
net = netx.hdf5.Network(net_config=sys.argv[1])
layers = []
for layer in net.layers:
    n = layer.neuron
    rec = {"type": type(layer).__name__, "shape": [int(s) for s in layer.shape],
           "du": int(n.du.init), "dv": int(n.dv.init), "vth": int(n.vth.init),
           "bias": np.asarray(n.bias_mant.init).tolist(), "bias_exp": int(n.bias_exp.init)}
    syn = getattr(layer, "synapse", None)
    if syn is not None:
        w = (syn.weight if hasattr(syn, "weight") else syn.weights).init
        rec["weight"] = (np.asarray(w, dtype=np.float64) * 2.0 ** syn.proc_params._parameters["weight_exp"]).tolist()
    layers.append(rec)
print(json.dumps(layers))
"""


@pytest.mark.skipif(not LAVA_PYTHON, reason="SNNSTUDY_LAVA_PYTHON unset: no Python with Lava's netx reader "
                                            "(bash .ci/lava.sh builds one and prints its path)")
def test_lava_netx_reader_loads_pool_free_export(tmp_path):
    import json
    import subprocess

    params = CubaParams(current_decay=0.5, voltage_decay=0.1, threshold=1.0)
    topo = {"conv1": {"channels": 3, "kernel": 3}, "conv2": {"channels": 4, "kernel": 3}, "dense": 8,
            "weight_scale": 6.0}
    net = trained_scnn(params, topo, (2, 8, 6))
    path = netx.export(net, tmp_path / "nopool.net")
    proc = subprocess.run([LAVA_PYTHON, "-c", LAVA_READER, str(path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    layers = json.loads(proc.stdout.strip().splitlines()[-1])
    assert [la["type"] for la in layers] == ["Input", "Conv", "Conv", "Dense", "Dense"]
    assert [la["shape"] for la in layers] == [[6, 8, 2], [6, 8, 3], [6, 8, 4], [8], [5]]  # Lava's (W, H, C)
    for la in layers:  # Lava's reader maps iDecay to du = iDecay - 1
        assert (la["du"], la["dv"], la["vth"]) == (params.current_decay_int - 1, params.voltage_decay_int,
                                                   params.threshold_int // 64)
    q = [torch.round(quantize_8bit(b.weight.detach().double()) * 64) for b in
         (net.features.conv1, net.features.conv2, net.head.dense1, net.head.dense2)]
    # conv: Lava holds (out, kx, ky, in), flipped in x and y (its reader flips the file's kernels)
    lava_conv = [torch.tensor(la["weight"], dtype=torch.float64) for la in layers[1:3]]
    for ours, theirs in zip(q[:2], lava_conv, strict=True):
        assert torch.equal(theirs, ours.flip(2, 3).permute(0, 3, 2, 1))
    for la, ours in zip(layers[3:], q[2:], strict=True):  # dense: (out, in), as lava-dl writes them
        assert torch.equal(torch.tensor(la["weight"], dtype=torch.float64), ours)
    # the norm's running mean travels as the neurons' bias: bias_mant = -64 q8(mean), per channel
    for la, block in zip(layers[1:], (net.features.conv1, net.features.conv2, net.head.dense1, net.head.dense2),
                         strict=True):
        mean = torch.round(quantize_8bit(block.neuron.running_mean.detach().double()) * 64)
        bias = torch.tensor(la["bias"], dtype=torch.float64).reshape(-1, mean.numel())  # (x, y, c) for conv
        assert la["bias_exp"] == 6 and bool(mean.abs().sum() > 0)
        assert torch.equal(bias, (-mean).expand_as(bias))


def _dense_layer(path):
    with h5py.File(path, "r") as f:
        return next(k for k in f["layer"] if f["layer"][k]["type"][()][0] == b"dense")


def test_a_net_file_declaring_a_huge_layer_is_refused_before_building_it(tmp_path):
    """A few bytes can declare a dense layer of 60000 features (14 GB as floats): the declared
    sizes must match the stored weight, and a weight declared but never stored is refused."""
    path = netx.export(make_net(), tmp_path / "m.net")
    layer = _dense_layer(path)
    with h5py.File(path, "r+") as f:
        g = f["layer"][layer]
        del g["inFeatures"]
        g["inFeatures"] = 60000
    with pytest.raises(ValueError, match=rf"m.net: /layer/{layer} declares a dense of \(\d+, 60000\) but its weight"):
        netx.load(path)
    path = netx.export(make_net(), tmp_path / "n.net")
    with h5py.File(path, "r+") as f:
        g = f["layer"][layer]
        del g["weight"], g["inFeatures"], g["outFeatures"]
        g.create_dataset("weight", shape=(60000, 60000), dtype="float32", chunks=(100, 100))  # never written
        g["inFeatures"], g["outFeatures"] = 60000, 60000
    assert path.stat().st_size < 1_000_000
    with pytest.raises(ValueError, match="n.net: .*weight declares"):
        netx.load(path)


# --- untrusted files: each malformed value is one line naming the file and the HDF5 key -------
# Layers of make_net(): 0 input, 1 pool, 2 conv (2 -> 4), 3 pool, 4 conv (4 -> 6), 5 flatten,
# 6 dense (96 -> 16), 7 dense (16 -> 5).


def _pool_kernel_0(f):
    for key in ("kernelSize", "stride"):
        replace_dataset(f"layer/1/{key}", np.array([0, 0], np.int64))(f)


BAD_NETS = {
    # the audit's cases: ZeroDivisionError, KeyError, "too many values to unpack"
    "pool_kernel_0": (_pool_kernel_0, r"/layer/1/kernelSize must be in \[1, "),
    "layer_missing": (lambda f: f.move("layer/2", "layer/x2"), r"/layer/2 is missing"),
    "neuron_missing": (lambda f: f.__delitem__("layer/2/neuron"), r"/layer/2/neuron is missing"),
    "kernel_3_values": (replace_dataset("layer/2/kernelSize", np.array([3, 3, 3])), r"/layer/2/kernelSize must be 2 integers"),
    # a value of the wrong type, shape or range
    "decay_out_of_range": (replace_dataset("layer/2/neuron/iDecay", np.int64(5000)), r"/layer/2/neuron/iDecay must be in \[0, "),
    "threshold_as_text": (replace_dataset("layer/2/neuron/vThMant", "80"), r"/layer/2/neuron/vThMant must be an integer"),
    "graded_spikes": (replace_dataset("layer/2/neuron/gradedSpike", True), r"/layer/2/neuron/gradedSpike must be false"),
    "type_as_number": (replace_dataset("layer/3/type", np.array([3])), r"/layer/3/type must be a string"),
    "unknown_type": (replace_dataset("layer/3/type", np.array([b"avgpool"], "S10")), r"/layer/3/type is an unsupported layer"),
    "input_size_0": (replace_dataset("layer/0/shape", np.array([2, 0, 16])), r"/layer/0/shape must be in \[1, "),
    "channels_mismatch": (replace_dataset("layer/0/shape", np.array([3, 16, 16])), r"/layer/2/inChannels is 2 but the layer "
                                                                            r"before gives 3"),
    "padding_huge": (replace_dataset("layer/2/padding", np.array([10**6, 10**6])), r"/layer/2/padding must be in \[0, 2\]"),
    "weight_nan": (replace_dataset("layer/4/weight", np.full((6, 4, 3, 3), np.nan, np.float32)), r"/layer/4/weight holds NaN"),
    "weight_beyond_float32": (replace_dataset("layer/7/weight", np.full((5, 16), 1e300)), r"/layer/7/weight holds NaN, "
                                                                                  r"infinite or beyond-float32"),
    "bias_wrong_length": (replace_dataset("layer/2/bias", np.ones(3, np.float32)), r"/layer/2/bias must be a real array of "
                                                                            r"shape \(4,\)"),
    "delay_nan": (lambda f: f["layer/6"].create_dataset("delay", data=np.full(16, np.nan, np.float32)),
                  r"/layer/6/delay holds NaN"),
}


@pytest.mark.parametrize("case", sorted(BAD_NETS))
def test_a_malformed_net_file_fails_in_one_line_naming_the_file_and_the_key(tmp_path, case):
    edit, message = BAD_NETS[case]
    expect_one_line_error_after_edit(netx.export(make_net(), tmp_path / f"{case}.net"), edit, netx.load, message)


def test_a_missing_or_foreign_net_file_is_named(tmp_path):
    expect_missing_and_foreign_named(tmp_path, netx.load, ".net", b"not hdf5 at all",
                                     "bad.net: not a readable netx file")
