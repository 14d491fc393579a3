"""The kernels' vector levels: every level this CPU runs is built, loaded when forced with
SNNSTUDY_ISA, and gives the pure-torch path's spikes (exact mode bit for bit, float mode too,
gradients to float rounding) and the same spikes as every other level."""

import json
import os
import subprocess
import sys

import pytest
import torch

from snnstudy import cbuild

LEVELS = cbuild.cpu_isa_levels()

# One training step of a small SCNN in float and exact mode, with the C kernels and then with the
# pure-torch path; the event engine against the dense exact network. Saves what it computed.
_SCRIPT = r"""
import json, sys, torch
from snnstudy.model import SCNN, CubaParams, EventSCNN, as_exact, native, blocks
out_path = sys.argv[1]
assert native.lib() is not None, "no kernels"
topology = {"input_pool": 2, "conv1": {"channels": 6, "kernel": 3, "padding": 1}, "pool1": 2,
            "conv2": {"channels": 8, "kernel": 3}, "pool2": 2, "dense": 24, "weight_scale": 6.0}
x = (torch.rand(3, 2, 20, 18, 33, generator=torch.Generator().manual_seed(2)) < 0.25).to(torch.uint8)
saved = {}
for mode in ("float", "exact"):
    for fused in (True, False):
        torch.manual_seed(0)
        net = SCNN((2, 20, 18), 5, topology, CubaParams(mode=mode, threshold=0.5), dropout=0.2)
        lib, can_fuse = native.lib, blocks.SpikingBlock.can_fuse_pool
        if not fused:
            native.lib = lambda: None
            blocks.SpikingBlock.can_fuse_pool = lambda *a: False
        torch.manual_seed(5)
        out = net(x)
        (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
        native.lib, blocks.SpikingBlock.can_fuse_pool = lib, can_fuse
        saved[f"{mode}/{'native' if fused else 'torch'}/out"] = out.detach()
        for name, p in net.named_parameters():
            saved[f"{mode}/{'native' if fused else 'torch'}/grad/{name}"] = p.grad.clone()
torch.manual_seed(1)
net = SCNN((2, 24, 20), 3, {"input_pool": 2, "conv1": {"channels": 16, "kernel": 5, "padding": 2}, "pool1": 2,
           "conv2": {"channels": 32, "kernel": 3, "padding": 1}, "pool2": 2, "dense": 48, "weight_scale": 4.0},
           CubaParams(threshold=0.6), dropout=0.0).eval()
xe = (torch.rand(2, 2, 24, 20, 30) < 0.2).to(torch.uint8)
saved["event/engine"] = EventSCNN(net)(xe)
saved["event/dense"] = as_exact(net)(xe)
torch.save(saved, out_path)
print(json.dumps({"isa": native.isa()}))
"""


def _run(level: str, tmp_path) -> dict:
    out = tmp_path / f"{level}.pt"
    env = {**os.environ, cbuild.ISA_ENV: level, "SNNSTUDY_REQUIRE_NATIVE": "1"}
    env.pop("SNNSTUDY_NATIVE", None)
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(out)], capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["isa"] == level
    return torch.load(out)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("isa")
    return {level: _run(level, tmp) for level in LEVELS}


@pytest.mark.parametrize("level", LEVELS)
def test_each_level_gives_the_torch_paths_spikes_and_gradients(results, level):
    got = results[level]
    for mode in ("float", "exact"):
        out, ref = got[f"{mode}/native/out"], got[f"{mode}/torch/out"]
        assert ref.abs().sum() > 0
        assert torch.equal(out, ref), f"{level} {mode}: output spikes differ from the torch path"
        for key in (k for k in got if k.startswith(f"{mode}/native/grad/")):
            b = got[key.replace("/native/", "/torch/")]
            torch.testing.assert_close(got[key], b, rtol=1e-4, atol=1e-4 * b.abs().max().item(), msg=key)
    assert got["event/dense"].sum() > 0
    assert torch.equal(got["event/engine"], got["event/dense"]), f"{level}: event engine spikes differ"


def test_every_level_gives_the_same_spikes(results):
    first, *rest = LEVELS
    for level in rest:
        for key in ("float/native/out", "exact/native/out", "event/engine"):
            assert torch.equal(results[level][key], results[first][key]), f"{key}: {level} differs from {first}"


def test_the_best_level_is_loaded_by_default(monkeypatch):
    monkeypatch.delenv(cbuild.ISA_ENV, raising=False)
    assert cbuild.isa_level() == LEVELS[-1]


def test_a_level_the_cpu_lacks_or_an_unknown_one_is_refused_in_one_line(monkeypatch):
    monkeypatch.setenv(cbuild.ISA_ENV, "avx9")
    with pytest.raises(cbuild.IsaError, match=r"SNNSTUDY_ISA='avx9' is not a vector level"):
        cbuild.isa_level()
    missing = [lv for lv in cbuild.ISA_LEVELS if lv not in LEVELS]
    if not missing:
        pytest.skip("this CPU runs every level")
    monkeypatch.setenv(cbuild.ISA_ENV, missing[0])
    with pytest.raises(cbuild.IsaError, match=rf"SNNSTUDY_ISA={missing[0]} needs CPU flags this CPU lacks"):
        cbuild.isa_level()


def test_cpu_levels_follow_the_cpu_flags(monkeypatch):
    import platform

    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    avx2 = set(cbuild.ISA_LEVELS["avx2"][1])
    monkeypatch.setattr(cbuild, "_cpu_flags", lambda: avx2 | {"sse2"})
    assert cbuild.cpu_isa_levels() == ["baseline", "avx2"]
    monkeypatch.setattr(cbuild, "_cpu_flags", lambda: (avx2 - {"fma"}) | set(cbuild.ISA_LEVELS["avx512"][1]) - {"fma"})
    assert cbuild.cpu_isa_levels() == ["baseline"]
    monkeypatch.setattr(cbuild, "_cpu_flags", lambda: set(cbuild.ISA_LEVELS["avx512"][1]))
    assert cbuild.cpu_isa_levels() == ["baseline", "avx2", "avx512"]
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    assert cbuild.cpu_isa_levels() == ["baseline"]
