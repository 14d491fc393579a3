"""Behavioural tests of the float-mode SLAYER CUBA core (neuron, blocks, networks, loss)."""

from __future__ import annotations

import json
from pathlib import Path
from types import MappingProxyType

import pytest
import torch
import torch.nn.functional as F

from snnstudy.model import SCNN, CubaLIF, CubaParams, FusionSCNN, SpikeRate, predict
from snnstudy.model.blocks import Conv, Dense, Flatten, Pool, SpikeDropout, delay_shift, to_time_major
from snnstudy.model.neuron import SPIKE_EPS, LeakyIntegrator

ORACLE = Path(__file__).parent / "data" / "lava_cuba_paper.npz"
PAPER_TOPOLOGY = {
    "input_pool": 4,
    "conv1": {"channels": 16, "kernel": 5},
    "pool1": 2,
    "conv2": {"channels": 32, "kernel": 3},
    "pool2": 2,
    "dense": 512,
}
TINY_TOPOLOGY = {
    "input_pool": 1,
    "conv1": {"channels": 4, "kernel": 3},
    "pool1": 2,
    "conv2": {"channels": 8, "kernel": 3},
    "pool2": 1,
    "dense": 32,
}


# ---------------------------------------------------------------------------------------------
# Naive per-step autograd reference, written from the spec independently of the module code.


class _RefSpike(torch.autograd.Function):
    @staticmethod
    def forward(ctx, v, theta, tau, scale):
        ctx.save_for_backward(v)
        ctx.consts = (theta, tau, scale)
        return (v >= theta).to(v.dtype)

    @staticmethod
    def backward(ctx, g):
        (v,) = ctx.saved_tensors
        theta, tau, scale = ctx.consts
        return g * scale / (2 * tau) * torch.exp(-torch.abs(v - theta) / tau), None, None, None


def reference_cuba(z, p: CubaParams, norm: bool = False):
    """Per-step CUBA with autograd; the reset is detached (ignored in backward) as in SLAYER."""
    theta = p.threshold + 0.01 / 4096
    tau = 100 * p.tau_grad * p.threshold
    scale = 0.1 * p.scale_grad
    steps = z.shape[-1]
    u, currents = torch.zeros_like(z[..., 0]), []
    for t in range(steps):
        u = (1 - p.current_decay) * u + z[..., t]
        currents.append(u)
    cur = torch.stack(currents, dim=-1)
    if norm:
        mu = cur.mean(dim=[0, *range(2, cur.dim())])
        cur = cur - mu.view(1, -1, *([1] * (cur.dim() - 2)))
    v_state, spikes, volts = torch.zeros_like(z[..., 0]), [], []
    for t in range(steps):
        v = (1 - p.voltage_decay) * v_state + cur[..., t]
        s = _RefSpike.apply(v, theta, tau, scale)
        v_state = v - (v * s).detach()  # hard reset, gradient passes as if no reset
        spikes.append(s)
        volts.append(v)
    return cur, torch.stack(volts, -1), torch.stack(spikes, -1)


DECAYS = [(1.0, 0.3), (0.5, 0.3), (0.1, 0.05), (0.0, 1.0), (0.25, 0.0)]


@pytest.mark.parametrize("current_decay,voltage_decay", DECAYS)
@pytest.mark.parametrize("shape", [(2, 3, 17), (2, 3, 4, 5, 9)])
@pytest.mark.parametrize("norm", [False, True])
def test_neuron_matches_naive_autograd_reference(current_decay, voltage_decay, shape, norm):
    torch.manual_seed(hash((current_decay, voltage_decay, shape, norm)) % 2**31)
    p = CubaParams(current_decay=current_decay, voltage_decay=voltage_decay)
    z = (torch.randn(shape, dtype=torch.float64) * 1.2 + 0.4).requires_grad_()
    z_ref = z.detach().clone().requires_grad_()
    neuron = CubaLIF(p, num_channels=shape[1], norm=norm).double()
    u, v, s = neuron.dynamics(z)
    u_ref, v_ref, s_ref = reference_cuba(z_ref, p, norm=norm)
    assert s.sum() > 0, "test input should make the neuron spike"
    torch.testing.assert_close(u, u_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(v, v_ref, rtol=0, atol=1e-12)
    assert torch.equal(s, s_ref)
    weight = torch.randn(shape, dtype=torch.float64)
    (g,) = torch.autograd.grad((s * weight).sum(), z)
    (g_ref,) = torch.autograd.grad((s_ref * weight).sum(), z_ref)
    assert g.abs().max() > 0
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("a", [0.0, 0.3, 0.95, 1.0])
def test_leaky_integrator_gradcheck(a):
    x = torch.randn(2, 3, 7, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda inp: LeakyIntegrator.apply(inp, a), (x,))
    y = LeakyIntegrator.apply(x, a)
    expected = torch.zeros_like(x[..., 0])
    for t in range(x.shape[-1]):
        expected = a * expected + x[..., t]
        torch.testing.assert_close(y[..., t], expected)


def test_time_loops_are_custom_functions_not_per_step_graph():
    z = torch.randn(2, 3, 50, requires_grad=True)
    s = CubaLIF(CubaParams(current_decay=0.5))(z)
    # one node per recurrence: the fused C neuron (or SpikingVoltage without the C kernels)
    assert type(s.grad_fn).__name__ in ("FusedNeuronBackward", "SpikingVoltageBackward")
    assert type(s.grad_fn.next_functions[0][0]).__name__ == "LeakyIntegratorBackward"


def test_identity_current_when_current_decay_is_one():
    z = torch.randn(2, 3, 5)
    neuron = CubaLIF(CubaParams(current_decay=1.0))
    assert neuron.current(z) is z


def test_constant_input_spike_train_by_hand():
    # v: 0.5, 0.85, 1.095, 1.2665 -> spike (reset) -> 0.5, 0.85, ... period 4.
    p = CubaParams(threshold=1.25, current_decay=1.0, voltage_decay=0.3)
    z = torch.full((1, 1, 12), 0.5, dtype=torch.float64)
    _, v, s = CubaLIF(p).dynamics(z)
    assert s[0, 0].nonzero().flatten().tolist() == [3, 7, 11]
    torch.testing.assert_close(v[0, 0, :4], torch.tensor([0.5, 0.85, 1.095, 1.2665], dtype=torch.float64))
    torch.testing.assert_close(v[0, 0, 4:8], v[0, 0, :4])


def test_current_decay_by_hand():
    p = CubaParams(current_decay=0.5, voltage_decay=1.0, threshold=10.0)
    z = torch.tensor([[[1.0, 0.0, 0.0, 2.0]]], dtype=torch.float64)
    u, v, s = CubaLIF(p).dynamics(z)
    torch.testing.assert_close(u[0, 0], torch.tensor([1.0, 0.5, 0.25, 2.125], dtype=torch.float64))
    torch.testing.assert_close(v, u)  # voltage_decay 1: no voltage memory
    assert s.sum() == 0


def test_hard_reset_and_threshold_eps():
    p = CubaParams(threshold=1.25, voltage_decay=0.3)
    z = torch.tensor([[[2.0, 0.0, 0.3, 1.25, 0.0]]], dtype=torch.float64)
    _, v, s = CubaLIF(p).dynamics(z)
    # spike at 0, reset to 0 (not 1.4), then 0.3 leaks into the 1.25 input: 0.21 + 1.25 -> spike.
    torch.testing.assert_close(v[0, 0], torch.tensor([2.0, 0.0, 0.3, 1.46, 0.0], dtype=torch.float64))
    assert s[0, 0].tolist() == [1.0, 0.0, 0.0, 1.0, 0.0]
    # Exactly at threshold does not spike: float mode includes lava's eps.
    _, _, s_eq = CubaLIF(p).dynamics(torch.full((1, 1, 1), 1.25, dtype=torch.float64))
    _, _, s_above = CubaLIF(p).dynamics(torch.full((1, 1, 1), 1.25 + 2 * SPIKE_EPS, dtype=torch.float64))
    assert s_eq.item() == 0.0 and s_above.item() == 1.0


def test_delayed_spikes_and_gradients_match_explicit_shift():
    p = CubaParams(current_decay=0.4)
    z = (torch.randn(2, 3, 4, 4, 11, dtype=torch.float64) + 0.6).requires_grad_()
    neuron = CubaLIF(p)
    weight = torch.randn_like(z)
    plain = delay_shift(neuron(z))
    fused = neuron(z, delay=True)
    assert torch.equal(plain, fused)
    assert torch.all(fused[..., 0] == 0)
    (g_plain,) = torch.autograd.grad((plain * weight).sum(), z)
    (g_fused,) = torch.autograd.grad((fused * weight).sum(), z)
    torch.testing.assert_close(g_plain, g_fused, rtol=1e-12, atol=1e-14)


def test_block_output_is_neuron_output_delayed_by_one_step():
    torch.manual_seed(0)
    block = Dense(6, 5, CubaParams(), norm=False, dropout=0.0).double()
    x = (torch.rand(3, 6, 20) < 0.5).double()
    out = block(x)
    spikes = block.neuron(block.synapse(x))
    assert spikes.sum() > 0
    assert torch.all(out[..., 0] == 0)
    assert torch.equal(out[..., 1:], spikes[..., :-1])


def test_dropout_mask_constant_over_time_and_scaled():
    torch.manual_seed(0)
    drop = SpikeDropout(0.5)
    s = torch.ones(64, 3, 2, 2, 10)
    out = drop(s)
    assert set(out.unique().tolist()) <= {0.0, 2.0}
    assert torch.equal(out, out[..., :1].expand_as(out))  # one decision per (sample, neuron)
    assert 0.3 < (out[..., 0] > 0).float().mean() < 0.7
    drop.eval()
    assert torch.equal(drop(s), s)
    mask = torch.tensor([[1, 0, 1]], dtype=torch.uint8)
    torch.testing.assert_close(
        SpikeDropout(0.2)(torch.ones(1, 3, 4), mask),
        torch.tensor([1.25, 0.0, 1.25]).view(1, 3, 1).expand(1, 3, 4),
    )


def test_conv_block_dropout_with_explicit_mask():
    torch.manual_seed(0)
    block = Conv(2, 4, 3, CubaParams(), norm=False, dropout=0.25).double()
    x = (torch.rand(2, 2, 6, 6, 12) < 0.4).double()
    mask = (torch.rand(2, 4, 6, 6) < 0.5).double()
    out = block(x, mask)
    ref = delay_shift(block.neuron(block.synapse(x))) * mask.unsqueeze(-1) / 0.75
    assert ref.sum() > 0
    torch.testing.assert_close(out, ref)


def test_mean_only_norm_train_and_eval():
    torch.manual_seed(0)
    neuron = CubaLIF(CubaParams(), num_channels=3, norm=True).double()
    z1 = torch.randn(4, 3, 5, 5, 8, dtype=torch.float64) + torch.tensor([1.0, -2.0, 0.5]).view(1, 3, 1, 1, 1)
    z2 = torch.randn(4, 3, 5, 5, 8, dtype=torch.float64) * 2
    mu1, mu2 = z1.mean(dim=(0, 2, 3, 4)), z2.mean(dim=(0, 2, 3, 4))
    u, _, _ = neuron.dynamics(z1)
    torch.testing.assert_close(u, z1 - mu1.view(1, 3, 1, 1, 1))
    torch.testing.assert_close(neuron.running_mean, 0.1 * mu1)
    neuron.dynamics(z2)
    torch.testing.assert_close(neuron.running_mean, 0.9 * 0.1 * mu1 + 0.1 * mu2)
    assert "running_mean" in dict(neuron.named_buffers())
    neuron.eval()
    before = neuron.running_mean.clone()
    u_eval, _, _ = neuron.dynamics(z1)
    torch.testing.assert_close(u_eval, z1 - before.view(1, 3, 1, 1, 1))
    assert torch.equal(neuron.running_mean, before)


def test_pool_is_exact_sum_pool_with_weight_scale():
    x = (torch.rand(2, 3, 9, 9, 5) < 0.5).double()
    block = Pool(3, CubaParams(), weight_scale=0.5)
    z = block.synapse(x)
    assert z.shape == (2, 3, 3, 3, 5)
    expected = 0.5 * x[:, :, :9, :9].reshape(2, 3, 3, 3, 3, 3, 5).sum(dim=(3, 5))
    assert torch.equal(z, expected)
    assert not hasattr(block.neuron, "running_mean")


def test_flatten_order_and_time_major_layout_is_transparent():
    x = torch.randn(2, 3, 4, 5, 6)
    flat = Flatten()(x)
    assert torch.equal(flat, x.reshape(2, 60, 6))
    assert torch.equal(Flatten()(to_time_major(x)), flat)
    xu = (torch.rand(2, 3, 4, 5, 6) < 0.5).to(torch.uint8)
    tm = to_time_major(xu, torch.float64)
    assert tm.dtype == torch.float64 and torch.equal(tm, xu.double())


def test_conv_and_dense_synapses_fold_time_correctly():
    torch.manual_seed(0)
    conv = Conv(2, 3, 3, CubaParams(), norm=False).double()
    x = torch.randn(2, 2, 5, 5, 4, dtype=torch.float64)
    z = conv.synapse(x)
    for t in range(4):
        ref = torch.nn.functional.conv2d(x[..., t], conv.weight, padding=1)
        torch.testing.assert_close(z[..., t], ref)
    dense = Dense(7, 3, CubaParams()).double()
    xd = torch.randn(2, 7, 4, dtype=torch.float64)
    torch.testing.assert_close(dense.synapse(xd), torch.einsum("oi,nit->not", dense.weight, xd))


def test_spike_rate_loss_by_hand():
    spikes = torch.zeros(2, 3, 4)
    spikes[0, 0, 0] = 1
    spikes[0, 1, :2] = 1
    label = torch.tensor([1, 0])
    # sample 0: rates (0.25, 0.5, 0) vs (0.03, 0.2, 0.03); sample 1: zeros vs (0.2, 0.03, 0.03)
    expected = 0.22**2 + 0.3**2 + 0.03**2 + 0.2**2 + 2 * 0.03**2
    assert SpikeRate()(spikes, label).item() == pytest.approx(expected, rel=1e-6)
    assert predict(spikes).tolist() == [1, 0]
    # moving window 2 on [1, 0, 1, 1]: causal means 0.5, 0.5, 0.5, 1.0 vs 0.2, summed over time.
    train = torch.tensor([[[1.0, 0.0, 1.0, 1.0]]])
    loss = SpikeRate(moving_window=2)(train, torch.tensor([0]))
    assert loss.item() == pytest.approx(3 * 0.3**2 + 0.8**2, rel=1e-6)


def _param_count(module):
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("in_shape,feature_size", [((2, 64, 64), 32 * 4 * 4), ((2, 120, 160), 32 * 7 * 10)])
def test_scnn_shapes_paper_topology(in_shape, feature_size):
    net = SCNN(in_shape, 11, PAPER_TOPOLOGY, CubaParams())
    assert net.feature_size == feature_size
    assert [type(m).__name__ for m in net.features] == ["Pool", "Conv", "Pool", "Conv", "Pool", "Flatten"]
    x = (torch.rand(2, *in_shape, 3) < 0.2).to(torch.uint8)
    out = net(x)
    assert out.shape == (2, 11, 3)
    assert net.extract(x).shape == (2, feature_size, 3)
    assert set(out.unique().tolist()) <= {0.0, 1.0}  # last layer has no dropout
    assert net.head.dense2.dropout.p == 0.0 and net.head.dense1.dropout.p == 0.1


def test_scnn_accepts_dictconfig_and_skips_unit_pools():
    omegaconf = pytest.importorskip("omegaconf")
    topo = omegaconf.OmegaConf.create({**TINY_TOPOLOGY, "input_pool": 1})
    net = SCNN((2, 8, 8), 3, topo, CubaParams())
    assert "input_pool" not in dict(net.features.named_children())
    assert net.feature_size == 8 * 4 * 4
    net2 = SCNN((2, 8, 8), 3, MappingProxyType(TINY_TOPOLOGY), CubaParams())
    assert _param_count(net2) == _param_count(net)


def test_scnn_rejects_zero_size_map():
    with pytest.raises(ValueError, match="pool2"):
        SCNN((2, 16, 16), 3, {**PAPER_TOPOLOGY, "input_pool": 4, "pool1": 2, "pool2": 4}, CubaParams())
    with pytest.raises(ValueError, match="input_pool"):
        SCNN((2, 3, 64), 3, PAPER_TOPOLOGY, CubaParams())


def _tiny(in_channels=2, topology=TINY_TOPOLOGY, seed=0):
    torch.manual_seed(seed)
    return SCNN((in_channels, 8, 8), 4, topology, CubaParams(), dropout=0.0)


def test_fusion_load_extractors_copies_exactly_and_rejects_mismatch():
    trained_event, trained_depth = _tiny(2, seed=1), _tiny(1, seed=2)
    # give the norms non-trivial statistics
    trained_event(torch.rand(2, 2, 8, 8, 5) < 0.5)
    trained_depth(torch.rand(2, 1, 8, 8, 5) < 0.5)
    fusion = FusionSCNN(_tiny(2, seed=3), _tiny(1, seed=4), n_classes=5, hidden=16)
    fusion.load_extractors(trained_event.state_dict(), trained_depth.state_dict())
    for extractor, source in ((fusion.event_features, trained_event), (fusion.depth_features, trained_depth)):
        src = source.state_dict()
        for key, value in extractor.state_dict().items():
            assert torch.equal(value, src["features." + key]), key
    assert fusion.feature_size == trained_event.feature_size + trained_depth.feature_size
    out = fusion(torch.rand(2, 2, 8, 8, 6) < 0.5, torch.rand(2, 1, 8, 8, 6) < 0.5)
    assert out.shape == (2, 5, 6)

    wide = _tiny(2, {**TINY_TOPOLOGY, "conv1": {"channels": 6, "kernel": 3}})
    before = {k: v.clone() for k, v in fusion.state_dict().items()}
    with pytest.raises(ValueError, match=r"features\.conv1\.weight"):
        fusion.load_extractors(wide.state_dict(), trained_depth.state_dict())
    missing = {k: v for k, v in trained_depth.state_dict().items() if k != "features.conv2.weight"}
    with pytest.raises(ValueError, match=r"features\.conv2\.weight"):
        fusion.load_extractors(trained_event.state_dict(), missing)
    for k, v in fusion.state_dict().items():  # failed loads change nothing
        assert torch.equal(v, before[k]), k
    with pytest.raises(ValueError, match="time"):
        fusion(torch.rand(2, 2, 8, 8, 6) < 0.5, torch.rand(2, 1, 8, 8, 7) < 0.5)


def test_fusion_freeze_extractors():
    fusion = FusionSCNN(_tiny(2), _tiny(1), n_classes=3, hidden=8)
    fusion.freeze_extractors(True)
    fusion.train()
    assert not any(p.requires_grad for p in fusion.event_features.parameters())
    assert not any(p.requires_grad for p in fusion.depth_features.parameters())
    assert all(p.requires_grad for p in fusion.head.parameters())
    assert not fusion.event_features.training and fusion.head.training
    fusion.freeze_extractors(False)
    assert all(p.requires_grad for p in fusion.parameters()) and fusion.event_features.training


def test_tiny_scnn_overfits_toy_problem():
    net = _tiny(2)
    gen = torch.Generator().manual_seed(1)
    x = (torch.rand(4, 2, 8, 8, 16, generator=gen) < 0.3).float()
    y = torch.arange(4)
    opt = torch.optim.Adam(net.parameters(), lr=0.05)
    loss_fn = SpikeRate()
    losses = []
    for _ in range(35):
        loss = loss_fn(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-5:]) < 0.5 * losses[0], losses


def test_gradients_reach_first_conv():
    net = _tiny(2)
    x = (torch.rand(2, 2, 8, 8, 10) < 0.3).float()
    SpikeRate()(net(x), torch.tensor([0, 1])).backward()
    assert net.features.conv1.weight.grad.abs().sum() > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    net = _tiny(2).double()
    x = (torch.rand(2, 2, 8, 8, 10) < 0.3).double()
    y = torch.tensor([0, 1])
    loss = SpikeRate()(net(x), y)
    loss.backward()
    grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    net_gpu = net.cuda()
    loss_gpu = SpikeRate()(net_gpu(x.cuda()), y.cuda())
    loss_gpu.backward()
    assert loss_gpu.item() == pytest.approx(loss.item(), rel=1e-9)
    for g, p in zip(grads, net_gpu.parameters(), strict=True):
        torch.testing.assert_close(p.grad.cpu(), g, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# lava-dl oracle (optional file). Float mode uses lava's quantized weights w_q32 / 32; it then
# differs from lava only by fixed-point state rounding and, with norm, lava's quantized mean.


@pytest.fixture(scope="module")
def oracle():
    if not ORACLE.exists():
        pytest.skip(f"oracle file {ORACLE} is absent")
    import numpy as np

    data = np.load(ORACLE)
    meta = json.loads(str(data["README"]))
    assert meta["neuron"]["threshold"] == 1.25
    return {k: torch.from_numpy(data[k]) for k in data.files if k != "README"}


def _oracle_block(case, oracle):
    w = oracle[f"{case}/w_q32"].double() / 32
    if case.startswith("dense"):
        block = Dense(
            w.shape[1], w.shape[0], CubaParams(), norm=case != "dense", dropout=0.1 if "drop" in case else 0.0
        )
    else:
        block = Conv(w.shape[1], w.shape[0], w.shape[2], CubaParams(), norm=case == "conv_norm", dropout=0.0)
    block = block.double()
    with torch.no_grad():
        block.weight.copy_(w.reshape(block.weight.shape))
    return block


@pytest.mark.parametrize("case", ["dense", "conv", "dense_norm", "dense_drop", "conv_norm"])
def test_float_mode_agrees_with_lava_oracle(case, oracle):
    block = _oracle_block(case, oracle)
    x = oracle[f"{case}/x"].double().requires_grad_()
    mask = oracle.get(f"{case}/drop_mask")
    out = block(x if x.dim() == 3 else to_time_major(x), mask)
    ref = oracle[f"{case}/out"].double()
    agree = torch.isclose(out, ref, rtol=1e-6, atol=1e-6).double().mean().item()
    loss = SpikeRate()(out.flatten(1, -2) if out.dim() == 5 else out, oracle[f"{case}/label"])
    if block.neuron.norm:  # lava subtracts a quantized mean: a few borderline spikes differ
        assert agree >= 0.95
        torch.testing.assert_close(
            block.neuron.running_mean, oracle[f"{case}/running_mean_after"].double(), rtol=1e-5, atol=1e-6
        )
        return
    assert agree >= 0.999
    assert loss.item() == pytest.approx(oracle[f"{case}/loss"].item(), rel=1e-4)
    loss.backward()
    for name, grad in (("grad_x", x.grad), ("grad_w", block.weight.grad)):
        ref_grad = oracle[f"{case}/{name}"].double().reshape(grad.shape)
        assert ((grad - ref_grad).norm() / ref_grad.norm()).item() < 1e-3, name


def test_pool_agrees_with_lava_oracle(oracle):
    x = oracle["pool4/x"].double().requires_grad_()
    block = Pool(4, CubaParams())
    out = block(to_time_major(x))
    assert torch.equal(out, oracle["pool4/out"].double())
    loss = SpikeRate()(out.flatten(1, -2), oracle["pool4/label"])
    assert loss.item() == pytest.approx(oracle["pool4/loss"].item(), rel=1e-5)
    loss.backward()
    ref = oracle["pool4/grad_x"].double()
    assert ((x.grad - ref).norm() / ref.norm()).item() < 1e-3


def test_gesture_pool_and_flatten_agree_with_lava_oracle(oracle):
    x = oracle["gesture/x"].double()
    assert torch.equal(Pool(4, CubaParams())(to_time_major(x)), oracle["gesture/block0_out"].double())
    assert torch.equal(Flatten()(oracle["gesture/block4_out"]), oracle["gesture/block5_out"])


# ---------------------------------------------------------------------------------------------
# Exact (lava fixed-point) mode against an independent integer reference written from the spec.


def _naive_exact(z: torch.Tensor, p: CubaParams, norm: bool):
    """Integer CUBA per the spec, in numpy int64, one neuron array per step."""
    import numpy as np

    dc, dv = round(4096 * p.current_decay), round(4096 * p.voltage_decay)
    theta = int(p.threshold * 64) / 64

    def rstz(x):
        return np.sign(x) * (np.abs(x) >> 12)

    zn = z.detach().numpy()
    steps = zn.shape[-1]
    U = np.zeros(zn.shape, dtype=np.int64)
    prev = np.zeros(zn.shape[:-1], dtype=np.int64)
    for t in range(steps):
        prev = rstz(prev * (4096 - dc)) + np.trunc(4096 * zn[..., t]).astype(np.int64)
        U[..., t] = prev
    u = U / 4096
    if norm:
        axes = (0, *range(2, u.ndim))
        mu = u.mean(axis=axes)
        u = u - (np.clip(np.round(32 * mu), -128, 127) / 32).reshape(1, -1, *[1] * (u.ndim - 2))
    V = np.zeros(u.shape, dtype=np.int64)
    vs = np.zeros(u.shape[:-1], dtype=np.int64)
    for t in range(steps):
        v = rstz(vs * (4096 - dv)) + np.trunc(4096 * u[..., t]).astype(np.int64)
        V[..., t] = v
        vs = np.where(v / 4096 >= theta + 0.01 / 4096, 0, v)
    return u, V / 4096, (V / 4096 >= theta + 0.01 / 4096).astype(np.float64)


EXACT_DECAYS = [(1.0, 0.3), (0.5, 0.3), (0.1, 0.05), (0.0, 1.0), (0.25, 0.0), (0.73, 0.11)]


@pytest.mark.parametrize("current_decay,voltage_decay", EXACT_DECAYS)
@pytest.mark.parametrize("norm", [False, True])
def test_exact_neuron_matches_integer_reference(current_decay, voltage_decay, norm):
    torch.manual_seed(7)
    p = CubaParams(threshold=1.1, current_decay=current_decay, voltage_decay=voltage_decay, mode="exact")
    z = (torch.randn(3, 4, 3, 3, 23, dtype=torch.float64) * 0.8 + 0.3).requires_grad_()
    neuron = CubaLIF(p, num_channels=4, norm=norm).double()
    u, v, s = neuron.dynamics(z)
    u_ref, v_ref, s_ref = _naive_exact(z, p, norm)
    assert s.sum() > 0 and (s == 0).any()
    assert torch.equal(u, torch.from_numpy(u_ref))
    assert torch.equal(v, torch.from_numpy(v_ref))
    assert torch.equal(s, torch.from_numpy(s_ref))
    # backward: per-step autograd with straight-through roundings and the quantized fractions
    weight = torch.randn_like(z)
    (g,) = torch.autograd.grad((s * weight).sum(), z)
    zr = z.detach().clone().requires_grad_()
    ac, av = p.retain_current, p.retain_voltage
    u_exact, v_exact = torch.from_numpy(u_ref), torch.from_numpy(v_ref)
    prev, cur = torch.zeros_like(zr[..., 0]), []
    for t in range(zr.shape[-1]):
        prev = ac * prev + zr[..., t]
        cur.append(prev)
    cur = torch.stack(cur, -1)
    if norm:
        cur = cur - cur.mean(dim=(0, 2, 3, 4), keepdim=True)
    cur = cur + (u_exact - cur).detach()
    state, spikes = torch.zeros_like(zr[..., 0]), []
    for t in range(zr.shape[-1]):
        vt = av * state + cur[..., t]
        vt = vt + (v_exact[..., t] - vt).detach()
        st = _RefSpike.apply(vt, p.spike_threshold, p.surrogate_tau, p.surrogate_scale)
        state = vt - (vt * st).detach()
        spikes.append(st)
    (g_ref,) = torch.autograd.grad((torch.stack(spikes, -1) * weight).sum(), zr)
    assert g.abs().max() > 0
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-12)


def test_exact_mode_plumbing_and_quantized_constants():
    p = CubaParams(threshold=1.26, current_decay=0.3, voltage_decay=0.3, mode="exact")
    assert p.current_decay_int == 1229 and p.retain_voltage == 2867 / 4096
    assert p.threshold_q == 80 / 64 and p.threshold_int == 80 * 64
    assert CubaLIF(CubaParams(), mode="exact").mode == "exact"
    assert CubaLIF(p).mode == "exact" and CubaLIF(p, mode="float").params.threshold_q == 1.26
    with pytest.raises(ValueError, match="mode"):
        CubaParams(mode="fixed")
    with pytest.raises(NotImplementedError, match="sparse"):
        CubaLIF(CubaParams(), mode="sparse")
    net = SCNN((2, 8, 8), 3, TINY_TOPOLOGY, CubaParams(mode="exact"))
    modes = {m.neuron.mode for m in net.modules() if hasattr(m, "neuron")}
    assert modes == {"exact"}


def test_exact_threshold_eps_and_hard_reset_by_hand():
    p = CubaParams(threshold=1.25, current_decay=1.0, voltage_decay=1.0, mode="exact")
    z = torch.tensor([[[1.25, 1.25 + 1 / 4096, 0.5]]], dtype=torch.float64)
    _, v, s = CubaLIF(p).dynamics(z)
    assert s.tolist() == [[[0.0, 1.0, 0.0]]]  # exactly at theta: no spike (eps), one LSB over: spike
    # voltage_decay 0.3: V = rstz(V * 2867) + trunc(4096 z): 0.9 -> 3686; 3686*2867/4096 = 2580.02
    # -> 2580; 1805.9 -> 1805, -3686 -> -1881; -1881*2867/4096 = -1316.6 -> -1316 (toward zero)
    p2 = CubaParams(voltage_decay=0.3, mode="exact")
    _, v2, _ = CubaLIF(p2).dynamics(torch.tensor([[[0.9, 0.0, -0.9, 0.0]]], dtype=torch.float64))
    assert (v2 * 4096).tolist() == [[[3686.0, 2580.0, -1881.0, -1316.0]]]


def test_exact_weight_quantization_straight_through():
    from snnstudy.model.neuron import quantize_8bit

    w = torch.tensor([0.01, 0.015625, 0.03, -5.0, 3.97, 4.5, -0.0468], requires_grad=True)
    q = quantize_8bit(w)
    assert (q * 32).tolist() == [0.0, 0.0, 1.0, -128.0, 127.0, 127.0, -1.0]  # half-to-even at 0.5
    q.sum().backward()
    assert w.grad.tolist() == [1.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0]
    block = Dense(4, 2, CubaParams(mode="exact"), norm=False)
    with torch.no_grad():
        block.weight.copy_(torch.tensor([[0.1, -0.2, 0.33, 9.0], [0.0, 0.01, -0.02, 0.04]]))
    assert torch.equal(block.effective_weight() * 32, torch.tensor([[3.0, -6.0, 11.0, 127.0], [0, 0, -1.0, 1.0]]))
    block.eval()
    assert torch.equal(block.effective_weight() * 32, torch.tensor([[3.0, -6.0, 11.0, 127.0], [0, 0, -1.0, 1.0]]))


def test_exact_norm_subtracts_quantized_mean_and_tracks_raw_mean():
    neuron = CubaLIF(CubaParams(mode="exact"), num_channels=2, norm=True).double()
    z = torch.zeros(1, 2, 4, dtype=torch.float64)
    z[0, 0] = torch.tensor([0.5, 0.25, 0.0, 0.0])  # mean 0.1875 -> q8 = 6/32
    z[0, 1] = 10.0  # mean 10 -> clamped to 254/64
    u, _, _ = neuron.dynamics(z)
    torch.testing.assert_close(u[0, 0], z[0, 0] - 6 / 32)
    torch.testing.assert_close(u[0, 1], z[0, 1] - 254 / 64)
    torch.testing.assert_close(neuron.running_mean, torch.tensor([0.01875, 1.0], dtype=torch.float64))
    neuron.eval()
    u_eval, _, _ = neuron.dynamics(z)
    torch.testing.assert_close(u_eval[0, 0], z[0, 0] - 1 / 32)  # q8(0.01875) = round(0.6)/32


def test_axonal_delay_shifts_per_channel_with_gradients():
    from snnstudy.model.blocks import AxonalDelay

    delay = AxonalDelay(3).double()
    with torch.no_grad():
        delay.delay.copy_(torch.tensor([0.0, 2.7, 70.0]))  # integer part; clamped to 62
    assert delay.integer_delay().tolist() == [0, 2, 62]
    x = torch.randn(2, 3, 8, dtype=torch.float64, requires_grad=True)
    out = delay(x)
    assert torch.equal(out[:, 0], x[:, 0])
    assert torch.equal(out[:, 1, 2:], x[:, 1, :-2]) and torch.all(out[:, 1, :2] == 0)
    assert torch.all(out[:, 2] == 0)
    g = torch.randn_like(out)
    out.backward(g)
    assert torch.equal(x.grad[:, 1, :-2], g[:, 1, 2:]) and torch.all(x.grad[:, 1, -2:] == 0)
    slope = out.detach() - torch.nn.functional.pad(out.detach()[..., :-1], (1, 0))
    torch.testing.assert_close(delay.delay.grad, -(g * slope).sum(dim=(0, 2)))
    block = Dense(4, 3, CubaParams(mode="exact"), norm=False, dropout=0.0, delay=True)
    assert block(torch.ones(1, 4, 5)).shape == (1, 3, 5)


def test_exact_block_dropout_mask_and_sum_pool():
    torch.manual_seed(3)
    p = CubaParams(mode="exact")
    block = Conv(2, 3, 3, p, norm=True, dropout=0.2).double()
    x = (torch.rand(2, 2, 5, 5, 9) < 0.5).double()
    mask = (torch.rand(2, 3, 5, 5) < 0.5).double()
    probe = Conv(2, 3, 3, p, norm=True, dropout=0.0).double()
    probe.load_state_dict(block.state_dict())
    ref = probe(x) * mask.unsqueeze(-1) / 0.8
    assert ref.sum() > 0
    torch.testing.assert_close(block(x, mask), ref)
    pool = Pool(2, p, weight_scale=0.51)  # exact mode quantizes the pool weight: 0.51 -> 16/32
    assert pool.pool_weight() == 0.5


@pytest.mark.parametrize("mode", ["float", "exact"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("shape", [(3, 5, 23), (2, 4, 3, 5, 19)])
@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("current_decay", [1.0, 0.25])
def test_fused_neuron_matches_unfused_ops(mode, dtype, shape, training, current_decay):
    """The fused C neuron (norm, voltage, dropout, delay) equals dynamics -> delay -> dropout:
    spikes exactly, input gradients to float rounding, running mean exactly."""
    from snnstudy.model import native

    if native.lib() is None:
        pytest.skip("no C compiler: the fused path is not used")
    torch.manual_seed(3)
    p = CubaParams(mode=mode, current_decay=current_decay, voltage_decay=0.2, threshold=0.75)
    fused, plain = (CubaLIF(p, num_channels=shape[1], norm=True).to(dtype) for _ in range(2))
    fused.train(training), plain.train(training)
    if not training:
        for n in (fused, plain):
            n.running_mean.copy_(torch.linspace(-0.3, 0.4, shape[1], dtype=dtype))
    z = (torch.randn(shape, dtype=dtype) * 0.8 + 0.5).requires_grad_()
    mask = (torch.rand(shape[:-1], dtype=dtype) < 0.7).to(dtype) / 0.7
    g_out = torch.randn(shape, dtype=dtype)
    s_fused = fused(z, delay=True, mask=mask)
    (gz_fused,) = torch.autograd.grad(s_fused, z, g_out)
    _, _, s = plain.dynamics(z, delay=True)
    s_plain = s * mask.unsqueeze(-1)
    (gz_plain,) = torch.autograd.grad(s_plain, z, g_out)
    assert type(s_fused.grad_fn).__name__ == "FusedNeuronBackward"
    assert torch.equal(s_fused, s_plain)
    assert s_plain.abs().sum() > 0
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(gz_fused, gz_plain, rtol=tol, atol=tol * gz_plain.abs().max().item())
    assert torch.equal(fused.running_mean, plain.running_mean)


def test_sum_pool_saves_nothing_and_spreads_gradient():
    from snnstudy.model.blocks import SumPool

    x = torch.randn(3, 2, 7, 9, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda inp: SumPool.apply(inp, 2, 0.75), (x,))
    ref = torch.nn.functional.avg_pool2d(x, 3, stride=3, divisor_override=1) * 1.5
    torch.testing.assert_close(SumPool.apply(x, 3, 1.5), ref)


@pytest.mark.parametrize("mode", ["float", "exact"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_network_pool_fusion_and_input_pool_kernel_match_unfused(mode, dtype, monkeypatch):
    """The network forward fuses conv -> sum pool (and runs the raw input pool in C); outputs,
    running means and every parameter gradient equal the block-by-block path."""
    from snnstudy.model import blocks, native

    if native.lib() is None:
        pytest.skip("no C compiler: nothing is fused")
    topology = {"input_pool": 2, "conv1": {"channels": 4, "kernel": 3}, "pool1": 2,
                "conv2": {"channels": 6, "kernel": 3}, "pool2": 2, "dense": 10, "weight_scale": 6.0}
    torch.manual_seed(0)
    net = SCNN((2, 18, 16), 3, topology, CubaParams(mode=mode, threshold=0.5), dropout=0.2).to(dtype)
    x = (torch.rand(2, 2, 18, 16, 15) < 0.3).to(torch.uint8) * 2
    twin = SCNN((2, 18, 16), 3, topology, CubaParams(mode=mode, threshold=0.5), dropout=0.2).to(dtype)
    twin.load_state_dict(net.state_dict())

    def run(model, fuse):
        if not fuse:
            monkeypatch.setattr(blocks.SpikingBlock, "can_fuse_pool", lambda *a: False)
            monkeypatch.setattr(native, "lib", lambda: None)  # also the unfused input pool / neuron
        torch.manual_seed(5)  # same dropout masks
        out = model(x)
        (out * torch.linspace(-1, 1, out.shape[-1], dtype=dtype)).sum().backward()
        monkeypatch.undo()
        return out

    out_fused, out_plain = run(net, True), run(twin, False)
    assert out_fused.abs().sum() > 0
    assert torch.equal(out_fused, out_plain)
    for (name, a), b in zip(net.named_parameters(), twin.parameters(), strict=True):
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        torch.testing.assert_close(a.grad, b.grad, rtol=tol, atol=tol * b.grad.abs().max().item(), msg=name)
    for a, b in zip(net.buffers(), twin.buffers(), strict=True):  # running means: the fused
        torch.testing.assert_close(a, b)  # path sums a channels-last tensor (another order)


@pytest.mark.parametrize("mode", ["float", "exact"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("shape,k,steps,top", [((2, 32, 16), 2, 48, 4), ((3, 40, 60), 4, 37, 4),
                                               ((1, 12, 18), 3, 16, 4), ((2, 16, 64), 4, 5, 4),
                                               ((2, 13, 35), 4, 33, 256), ((8, 16, 37), 16, 20, 256)])
def test_input_pool_kernel_equals_the_torch_sum(mode, dtype, shape, k, steps, top, monkeypatch):
    """The C input pool (vector tiles of 16 steps x 16 outputs, scalar edges, uint16 sums up to
    16 x 16 x 255, rows and columns past the last window dropped) gives exactly the torch sum
    pool, with a pool weight and in both modes."""
    from snnstudy.model import native

    if native.lib() is None:
        pytest.skip("no C compiler")
    pool = Pool(k, CubaParams(mode=mode), weight_scale=6.0)
    gen = torch.Generator().manual_seed(3)
    x = torch.randint(0, top, (2, *shape, steps), generator=gen, dtype=torch.uint8)
    ours = pool.synapse_raw(x, dtype)
    monkeypatch.setattr(native, "lib", lambda: None)
    ref = pool.synapse_raw(x, dtype)
    assert ours.abs().sum() > 0 and ours.shape == ref.shape and ours.dtype == dtype
    assert torch.equal(ours, ref)


def test_fused_neuron_refuses_a_second_backward():
    from snnstudy.model import native

    if native.lib() is None:
        pytest.skip("no C compiler: the fused path is not used")
    z = torch.randn(2, 3, 9, requires_grad=True)
    s = CubaLIF(CubaParams())(z + 1.0)
    s.sum().backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="backward ran twice"):
        s.sum().backward()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("geometry", [(2, 16, 5, 2, 12, 12), (16, 32, 3, 1, 8, 8), (3, 5, 3, 0, 7, 9),
                                      (2, 4, 5, 3, 6, 5), (1, 3, 1, 0, 4, 4)])
def test_zero_skipping_conv_matches_conv2d(dtype, channels_last, geometry):
    """The C conv that loops over non-zero inputs gives conv2d's output and both gradients (float
    rounding only), for any input values and paddings, channel-first or channels-last frames."""
    from snnstudy.model import blocks, native

    if native.lib() is None:
        pytest.skip("no C compiler: the zero-skipping synapse is not used")
    c, o, k, pad, h, w = geometry
    gen = torch.Generator().manual_seed(5)
    x = (torch.rand(6, c, h, w, generator=gen) < 0.1).to(dtype) * (1 + torch.rand(6, c, h, w, generator=gen))
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    weight = torch.randn(o, c, k, k, dtype=dtype, generator=gen, requires_grad=True)
    x_ref, x_ours = x.clone().requires_grad_(), x.clone().requires_grad_()
    y_ref = F.conv2d(x_ref, weight, padding=pad)
    g = torch.randn(y_ref.shape, dtype=dtype, generator=gen)
    grads_ref = torch.autograd.grad(y_ref, (x_ref, weight), g)
    y = blocks.conv_synapse(x_ours, weight, pad)
    assert type(y.grad_fn).__name__ == "SpikeConvBackward"
    grads = torch.autograd.grad(y, (x_ours, weight), g)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(y, y_ref, rtol=tol, atol=tol)
    for ours, ref in zip(grads, grads_ref, strict=True):
        assert ((ours - ref).norm() / ref.norm()).item() < tol


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("out_features", [11, 128, 300])
@pytest.mark.parametrize("binary", [False, True])
def test_zero_skipping_linear_matches_linear(dtype, out_features, binary, monkeypatch):
    """Also with 0/1 inputs, which backward keeps as uint8 (PACK_MIN_BYTES lowered to use it)."""
    from snnstudy.model import blocks, native

    if native.lib() is None:
        pytest.skip("no C compiler: the zero-skipping synapse is not used")
    monkeypatch.setattr(blocks, "PACK_MIN_BYTES", 0)
    gen = torch.Generator().manual_seed(6)
    x = ((torch.rand(3, 70, 200, generator=gen) < 0.05).to(dtype) / (1.0 if binary else 0.9)).requires_grad_()
    weight = torch.randn(out_features, 200, dtype=dtype, generator=gen, requires_grad=True)
    y_ref = F.linear(x, weight)
    g = torch.randn(y_ref.shape, dtype=dtype, generator=gen)
    grads_ref = torch.autograd.grad(y_ref, (x, weight), g)
    y = blocks.linear_synapse(x, weight)
    assert type(y.grad_fn.next_functions[0][0]).__name__ == "SpikeLinearBackward"
    grads = torch.autograd.grad(y, (x, weight), g)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(y, y_ref, rtol=tol, atol=tol)
    for ours, ref in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(ours, ref, rtol=tol, atol=tol * ref.abs().max().item())


def test_zero_skipping_synapse_is_bit_exact_on_the_exact_grid_and_steps_aside_when_dense():
    """Spikes times 8-bit weights (multiples of 1/32) sum exactly in float32, in any order: exact
    mode stays bit for bit. Above SPARSE_MAX_RATE non-zero inputs the dense op runs."""
    from snnstudy.model import blocks, native

    if native.lib() is None:
        pytest.skip("no C compiler: the zero-skipping synapse is not used")
    gen = torch.Generator().manual_seed(7)
    x = (torch.rand(40, 16, 10, 10, generator=gen) < 0.1).float().contiguous(memory_format=torch.channels_last)
    weight = torch.randint(-128, 128, (32, 16, 3, 3), generator=gen).float() / 32
    weight.requires_grad_()
    y = blocks.conv_synapse(x, weight, 1)
    assert type(y.grad_fn).__name__ == "SpikeConvBackward"
    assert torch.equal(y, F.conv2d(x.double(), weight.detach().double(), padding=1).float())
    dense = (torch.rand(40, 16, 10, 10, generator=gen) < 0.6).float().requires_grad_()
    assert type(blocks.conv_synapse(dense, weight, 1).grad_fn).__name__ != "SpikeConvBackward"


@pytest.mark.parametrize("mode", ["float", "exact"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("pooled", [False, True])
def test_norm_link_between_zero_skipping_conv_and_neuron_changes_nothing(mode, dtype, pooled, monkeypatch):
    """The zero-skipping conv hands its channel sums to the neuron's batch norm, and the neuron
    leaves the norm's gradient to the conv (NormLink): spikes, running means and the input and
    weight gradients are those of the dense conv with the neuron's own norm."""
    from snnstudy.model import blocks, native, neuron

    if native.lib() is None:
        pytest.skip("no C compiler: the zero-skipping synapse is not used")
    p = CubaParams(mode=mode, threshold=0.5)
    torch.manual_seed(2)
    conv = Conv(3, 4, 3, p, dropout=0.2, weight_scale=5.0).to(dtype)
    pool = Pool(2, p)
    x = ((torch.rand(2, 3, 8, 6, 30) < 0.15).to(dtype))
    seen = []
    real = neuron.FusedNeuron.apply
    monkeypatch.setattr(neuron.FusedNeuron, "apply", lambda *a: seen.append(a[11]) or real(*a))  # a[11]: link

    def run(dense):
        net = __import__("copy").deepcopy(conv).train()
        saved = blocks.SPARSE_MAX_RATE
        blocks.SPARSE_MAX_RATE = -1.0 if dense else saved
        try:
            xin = to_time_major(x).requires_grad_()
            torch.manual_seed(9)
            z, link = net.synapse_linked(xin)
            assert (link is None) == dense
            out = net.activate_pooled(z, pool, consume=True, link=link) if pooled else \
                net.activate(z, consume=True, link=link)
            (out * torch.linspace(-1, 2, out.shape[-1], dtype=dtype)).sum().backward()
        finally:
            blocks.SPARSE_MAX_RATE = saved
        return out, xin.grad, net.weight.grad, net.neuron.running_mean

    linked, plain = run(False), run(True)
    assert isinstance(seen[0], neuron.NormLink) and seen[1] is None
    assert torch.equal(linked[0], plain[0]) and linked[0].abs().sum() > 0
    tol = 1e-5 if dtype == torch.float32 else 1e-11
    for a, b in zip(linked[1:], plain[1:], strict=True):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol * b.abs().max().item())


@pytest.mark.parametrize("mode", ["float", "exact"])
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("hwk", [(7, 9, 2), (9, 6, 3), (15, 20, 2), (4, 5, 4)])
def test_fused_pool_drops_the_rows_and_columns_past_the_last_window(mode, channels_last, hwk):
    """The neuron fused with a k x k sum pool equals neuron -> SumPool (avg_pool2d's floor: no
    window for the trailing rows/columns) where H or W is not a multiple of k, in both layouts."""
    from snnstudy.model import native

    if native.lib() is None:
        pytest.skip("no C compiler: the fused path is not used")
    h, w, k = hwk
    p = CubaParams(mode=mode, threshold=0.6)
    torch.manual_seed(4)
    block = Conv(2, 3, 3, p, dropout=0.2).double()
    pool = Pool(k, p, weight_scale=1.5)
    z0 = torch.randn(2, 5, h, w, 3, dtype=torch.float64) + 0.4  # (N, T, H, W, C) or (N, T, C, H, W)
    base = z0.permute(0, 4, 2, 3, 1) if channels_last else z0.permute(0, 1, 4, 2, 3).contiguous().permute(0, 2, 3, 4, 1)

    def run(fused):
        z = base.detach().clone(memory_format=torch.preserve_format).requires_grad_()
        torch.manual_seed(8)
        out = block.activate_pooled(z, pool) if fused else pool.synapse(block.activate(z))
        (out * torch.linspace(-1, 1, out.shape[-1], dtype=out.dtype)).sum().backward()
        return out, z.grad

    assert block.can_fuse_pool(base, pool)
    (a, ga), (b, gb) = run(True), run(False)
    assert a.shape == (2, 3, h // k, w // k, 5) and a.abs().sum() > 0
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("mode", ["float", "exact"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("geometry", [(8, 6, 2, True), (7, 9, 2, False), (6, 6, 3, True)])
@pytest.mark.parametrize("pack", [False, True])
@pytest.mark.parametrize("channels_last", [False, True])
def test_conv_fused_with_neuron_and_pool_matches_the_blocks(mode, dtype, training, geometry, pack, channels_last,
                                                           monkeypatch):
    """SpikeConvNeuron (conv, neuron and pool sums in one pass, z never stored, the batch mean
    from the input sums) equals conv -> neuron -> sum pool: spikes exactly, running means,
    input and weight gradients to float rounding."""
    from snnstudy.model import blocks, native

    if native.lib() is None:
        pytest.skip("no C compiler: nothing is fused")
    h, w, k, x_grad = geometry
    monkeypatch.setattr(blocks, "PACK_MIN_BYTES", 0 if pack else 1 << 40)  # the saved spikes as uint8, or not
    p = CubaParams(mode=mode, threshold=0.5)
    torch.manual_seed(3)
    conv = Conv(3, 4, 3, p, dropout=0.2, weight_scale=5.0).to(dtype).train(training)
    if not training:
        conv.neuron.running_mean.copy_(torch.linspace(-0.2, 0.3, 4))
    pool = Pool(k, p, weight_scale=1.0)
    x = (torch.rand(2, 3, h, w, 25) < 0.15).to(dtype)

    def run(fused):
        net = __import__("copy").deepcopy(conv)
        xin = x.permute(0, 4, 2, 3, 1).contiguous().permute(0, 4, 2, 3, 1) if channels_last else to_time_major(x)
        xin = xin.requires_grad_(x_grad)
        torch.manual_seed(9)
        if fused:
            out = blocks.conv_neuron(net, xin, pool)
            assert type(out.grad_fn).__name__ == "SpikeConvNeuronBackward"
        else:
            out = pool.synapse(net.activate(F.conv2d(blocks.fold_time(xin), net.effective_weight(),
                                                     padding=1).unflatten(0, (2, 25)).permute(0, 2, 3, 4, 1)))
        (out * torch.linspace(-1, 2, out.shape[-1], dtype=dtype)).sum().backward()
        return out, xin.grad, net.weight.grad, net.neuron.running_mean

    fused, plain = run(True), run(False)
    assert torch.equal(fused[0], plain[0]) and fused[0].abs().sum() > 0
    tol = 1e-5 if dtype == torch.float32 else 1e-11
    for a, b in zip(fused[1:], plain[1:], strict=True):
        if b is None:
            assert a is None
            continue
        torch.testing.assert_close(a, b, rtol=tol, atol=tol * max(b.abs().max().item(), 1e-30))


def test_buffer_cache_reuses_only_free_buffers_and_keeps_layouts():
    from snnstudy.model import buffers

    cache = buffers.BufferCache()
    n = buffers.MIN_BYTES // 4 * 2
    a = cache.empty((n,), torch.float32)
    b = cache.empty((n,), torch.float32)
    assert a.data_ptr() != b.data_ptr()  # a is still in use
    ptr = a.data_ptr()
    view = a[:10]
    del a
    assert cache.empty((n,), torch.float32).data_ptr() != ptr  # a view still uses its storage
    del view
    assert cache.empty((2, n // 2), torch.float32).data_ptr() == ptr  # free again: reused
    like = torch.empty(8, 5, 3, 4, 16).permute(0, 4, 2, 3, 1)
    out = buffers.empty_like(like)
    assert out.shape == like.shape and out.stride() == like.stride()


@pytest.mark.parametrize("mode", ["float", "exact"])
def test_conv_fused_without_a_graph_writes_no_voltage_and_gives_the_same_spikes(mode):
    from snnstudy.model import blocks, native

    if native.lib() is None:
        pytest.skip("no C compiler: nothing is fused")
    torch.manual_seed(1)
    p = CubaParams(mode=mode, threshold=0.5)
    conv = Conv(2, 4, 3, p, dropout=0.0, weight_scale=5.0).eval()
    x = to_time_major((torch.rand(2, 2, 9, 8, 30) < 0.15).float())
    with_graph = blocks.conv_neuron(conv, x, Pool(2, p))
    with torch.no_grad():
        without = blocks.conv_neuron(conv, x, Pool(2, p))
    assert without.grad_fn is None and with_graph.grad_fn is not None
    assert torch.equal(without, with_graph) and without.abs().sum() > 0


def test_every_openmp_region_of_the_kernels_takes_torchs_thread_count():
    """Study workers set torch's threads to cores // workers; the C kernels follow because every
    parallel region is sized by the thread count the caller passes (torch.get_num_threads()),
    not by OpenMP's default of all cores."""
    import re

    from snnstudy.model import native

    regions = [(src.name, line) for src in native.SOURCES for line in src.read_text().splitlines()
               if re.search(r"omp parallel", line)]
    assert len(regions) > 10
    assert [r for r in regions if "num_threads(" not in r[1]] == []


@pytest.mark.parametrize("mode", ["float", "exact"])
def test_channels_first_hint_changes_only_the_spikes_memory_layout(mode):
    """``channels_first=True`` (what a layer before a Flatten asks for) writes the spikes of
    channels-last neurons channel-first per step, and backward reads their gradient in that
    layout: the same spikes and the same input gradient, bit for bit, as without the hint."""
    from snnstudy.model import native

    if native.lib() is None:
        pytest.skip("no C compiler: the hint only applies to the fused C kernels")
    torch.manual_seed(4)
    p = CubaParams(mode=mode, threshold=0.5)
    z0 = torch.randn(3, 9, 5, 6, 5)  # (N, T, H, W, C) memory
    mask = (torch.rand(3, 5, 5, 6) < 0.8).float() / 0.8
    results = []
    for hint in (False, True):
        lif = CubaLIF(p, num_channels=5, norm=True).train()
        z = z0.clone().permute(0, 4, 2, 3, 1).requires_grad_()  # logical (N, C, H, W, T)
        out = lif(z.clone(), delay=True, mask=mask, consume=True, channels_first=hint)
        if hint:  # channel-first, time-major memory: (N, T, C, H, W) contiguous
            assert out.permute(0, 4, 1, 2, 3).is_contiguous()
        (out * torch.linspace(-1, 2, out.numel()).view(out.shape)).sum().backward()
        results.append((out.detach(), z.grad, lif.running_mean.clone()))
    assert results[0][0].abs().sum() > 0
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def test_scnn_flatten_reads_the_last_pool_spikes_without_a_copy():
    """The last pool's spikes are written channel-first, so the Flatten before the head is a view."""
    from snnstudy.model import native

    if native.lib() is None:
        pytest.skip("no C compiler")
    topo = {"input_pool": 2, "conv1": {"channels": 4, "kernel": 3}, "pool1": 2,
            "conv2": {"channels": 6, "kernel": 3}, "pool2": 2, "dense": 8}
    torch.manual_seed(1)
    net = SCNN((2, 16, 16), 3, topo, CubaParams(threshold=0.3), dropout=0.1).train()
    x = (torch.rand(2, 2, 16, 16, 12) < 0.3).to(torch.uint8)
    feats = net.extract(x)
    assert feats.shape == (2, 6 * 2 * 2, 12)
    assert feats.transpose(1, 2).is_contiguous() and feats._base is not None  # a view of the spikes
