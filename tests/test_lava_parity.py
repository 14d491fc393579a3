"""Exact mode against a lava-dl 0.6.0 oracle file: forward bit for bit, gradients to 1e-5.

The oracle defaults to ``tests/data/lava_cuba_paper.npz``; ``SNNSTUDY_LAVA_ORACLE=/path.npz
pytest -k lava`` checks any oracle of the same format. Neuron, loss and dropout parameters are
read from the file's ``README`` entry, the cases from its keys, and each block's shape (kernel,
padding, norm, dropout) from the arrays, so nothing here is tied to one parameter set.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from snnstudy.model import SCNN, CubaParams, SpikeRate
from snnstudy.model.blocks import Conv, Dense, Pool, to_time_major
from snnstudy.model.neuron_models import neuron_params

DEFAULT_ORACLE = Path(__file__).parent / "data" / "lava_cuba_paper.npz"
GRAD_RTOL = 1e-5


def _oracle_path() -> Path:
    return Path(os.environ.get("SNNSTUDY_LAVA_ORACLE", DEFAULT_ORACLE))


def _load():
    path = _oracle_path()
    if not path.exists():
        raise FileNotFoundError(f"lava oracle {path} does not exist (SNNSTUDY_LAVA_ORACLE)")
    data = np.load(path)
    if "README" not in data.files:
        raise KeyError(f"{path}: no 'README' entry")
    meta = json.loads(str(data["README"]))
    arrays = {k: data[k] for k in data.files if k != "README"}
    return path, meta, arrays


PATH, META, ARRAYS = _load()
CASES = sorted({k.split("/")[0] for k in ARRAYS})
SIMPLE_CASES = [c for c in CASES if c != "gesture"]


def _need(case: str, key: str) -> np.ndarray:
    full = f"{case}/{key}"
    if full not in ARRAYS:
        raise KeyError(f"{PATH}: missing key {full!r}")
    return ARRAYS[full]


def _params() -> CubaParams:
    """The oracle's neuron, through the one builder a ``neuron`` config goes through."""
    try:
        cuba = {k: META["neuron"][k] for k in ("threshold", "current_decay", "voltage_decay", "tau_grad", "scale_grad")}
        # the block's own settings (dropout, norm) are not the neuron's params; lava's requires_grad is no config
        return neuron_params({"name": "cuba", **cuba, "mode": "exact", "dropout": 0.0, "norm": "none"})
    except KeyError as exc:
        raise KeyError(f"{PATH}: README['neuron'] lacks {exc}") from exc


def _loss_fn() -> SpikeRate:
    loss = META.get("loss", {})
    if loss.get("type", "SpikeRate") != "SpikeRate" or loss.get("reduction", "sum") != "sum":
        raise ValueError(f"{PATH}: README['loss'] = {loss!r}; only SpikeRate with reduction 'sum' is known")
    return SpikeRate(float(loss["true_rate"]), float(loss["false_rate"]), loss.get("moving_window"))


def _t(a: np.ndarray, dtype=None) -> torch.Tensor:
    t = torch.from_numpy(np.ascontiguousarray(a))
    return t.to(dtype) if dtype is not None else t


def _assert_grad(name: str, got: torch.Tensor, ref: np.ndarray) -> None:
    ref_t = _t(ref, torch.float64).reshape(got.shape)
    got = got.detach().double()
    scale = ref_t.abs().max().item()
    assert scale > 0, f"{name}: the oracle gradient is all zero, nothing to compare"
    rel = ((got - ref_t).norm() / ref_t.norm()).item()
    worst = ((got - ref_t).abs().max() / scale).item()
    assert rel < GRAD_RTOL and worst < GRAD_RTOL, f"{name}: relative error {rel:.2e} (norm), {worst:.2e} (max)"


def _assert_equal(name: str, got: torch.Tensor, ref: np.ndarray) -> None:
    """Bit equality in the oracle's dtype (a float64 run's 1/(1-p) dropout scale is compared after
    rounding to float32; every other value is a dyadic that both dtypes hold exactly)."""
    ref_t = _t(ref)
    got = got.detach().to(ref_t.dtype)
    assert got.shape == ref_t.shape, f"{name}: shape {tuple(got.shape)} vs oracle {tuple(ref_t.shape)}"
    bad = (got != ref_t).sum().item()
    assert bad == 0, f"{name}: {bad} of {got.numel()} values differ from lava"


def _pad(x_shape, out_shape, kernel: int) -> int:
    pad2 = out_shape[2] - x_shape[2] + kernel - 1
    if pad2 % 2 or pad2 < 0:
        raise ValueError(f"cannot infer a symmetric padding from {x_shape} -> {out_shape}, kernel {kernel}")
    return pad2 // 2


def _block(case: str, dtype: torch.dtype):
    """The single block a simple case describes, with lava's raw weights loaded."""
    p = _params()
    x, out, w = _need(case, "x"), _need(case, "out"), _need(case, "w_raw")
    norm = f"{case}/running_mean_after" in ARRAYS
    dropout = float(META["dropout_p"]) if f"{case}/drop_mask" in ARRAYS else 0.0
    if f"{case}/grad_w" not in ARRAYS:  # a pool: fixed weight, no learnable parameters
        kernel = w.shape[2]
        block = Pool(kernel, p, weight_scale=float(w.reshape(-1)[0]), dropout=dropout)
    elif x.ndim == 3:
        block = Dense(w.shape[1], w.shape[0], p, norm=norm, dropout=dropout)
    else:
        kernel = w.shape[2]
        block = Conv(w.shape[1], w.shape[0], kernel, p, padding=_pad(x.shape, out.shape, kernel), norm=norm,
                     dropout=dropout)
    block = block.to(dtype)
    if hasattr(block, "weight"):
        with torch.no_grad():
            block.weight.copy_(_t(w).reshape(block.weight.shape))
    return block


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("case", SIMPLE_CASES)
def test_lava_block_parity(case, dtype):
    block = _block(case, dtype)
    x = _t(_need(case, "x"), dtype)
    x_in = (x if x.dim() == 3 else to_time_major(x)).requires_grad_()
    mask = _t(ARRAYS[f"{case}/drop_mask"]) if f"{case}/drop_mask" in ARRAYS else None

    # currents (after the norm) and pre-reset voltages, on a copy so the running mean moves once
    probe = copy.deepcopy(block)
    u, v, _ = probe.neuron.dynamics(probe.synapse(x_in.detach()))
    _assert_equal(f"{case}/current", u, _need(case, "current"))
    _assert_equal(f"{case}/voltage", v, _need(case, "voltage"))
    if hasattr(block, "weight"):
        w_q32 = (block.effective_weight().detach() * 32).round()
        _assert_equal(f"{case}/w_q32", w_q32, _need(case, "w_q32").reshape(w_q32.shape).astype(np.float64))

    out = block(x_in, mask)
    _assert_equal(f"{case}/out", out, _need(case, "out"))
    loss = _loss_fn()(out, _t(_need(case, "label")))
    ref_loss = float(_need(case, "loss"))
    assert loss.item() == pytest.approx(ref_loss, rel=1e-6, abs=1e-9), f"{case}/loss"
    if block.neuron.norm:
        torch.testing.assert_close(
            block.neuron.running_mean.double(), _t(_need(case, "running_mean_after"), torch.float64),
            rtol=1e-6, atol=1e-8, msg=f"{case}/running_mean_after",
        )
    loss.backward()
    _assert_grad(f"{case}/grad_x", x_in.grad, _need(case, "grad_x"))
    if hasattr(block, "weight"):
        _assert_grad(f"{case}/grad_w", block.weight.grad, _need(case, "grad_w"))


def _gesture_net(dtype: torch.dtype) -> SCNN:
    """The gesture case's network, sized from its arrays (block0..7 = pool, conv, pool, conv, pool,
    flatten, dense, dense)."""
    g = "gesture"
    x = _need(g, "x")
    w1, w3, w6, w7 = (_need(g, f"block{i}_w_raw") for i in (1, 3, 6, 7))
    pools = [int(_need(g, f"block{i}_w_raw").shape[2]) for i in (0, 2, 4)]
    pads = [_pad(_need(g, f"block{i - 1}_out").shape, _need(g, f"block{i}_out").shape, w.shape[2])
            for i, w in ((1, w1), (3, w3))]
    topology = {
        "input_pool": pools[0],
        "conv1": {"channels": w1.shape[0], "kernel": w1.shape[2], "padding": pads[0]},
        "pool1": pools[1],
        "conv2": {"channels": w3.shape[0], "kernel": w3.shape[2], "padding": pads[1]},
        "pool2": pools[2],
        "dense": w6.shape[0],
    }
    net = SCNN(tuple(x.shape[1:4]), w7.shape[0], topology, _params(), dropout=0.0, norm=True).to(dtype)
    blocks = _gesture_blocks(net)
    with torch.no_grad():
        for i, blk in enumerate(blocks):
            w = _need(g, f"block{i}_w_raw") if i != 5 else None
            if isinstance(blk, Pool):
                blk.weight_scale = float(w.reshape(-1)[0])
            elif w is not None:
                blk.weight.copy_(_t(w).reshape(blk.weight.shape))
    return net


def _gesture_blocks(net: SCNN) -> list:
    blocks = [*net.features.children(), *net.head.children()]
    if len(blocks) != 8:
        raise ValueError(f"gesture network has {len(blocks)} blocks, the oracle describes 8")
    return blocks


def _run_gesture(dtype: torch.dtype) -> dict:
    """One train-mode forward/backward of the gesture network, then one eval forward."""
    g = "gesture"
    net = _gesture_net(dtype)
    blocks = _gesture_blocks(net)
    x = _t(_need(g, "x"))
    h = to_time_major(x, dtype)
    res = {"outs": []}
    for i, blk in enumerate(blocks):
        h = blk(h)
        if i == 0:
            first = h.requires_grad_()  # lava reports the gradient arriving at block 0's output
        res["outs"].append(h.detach())
    res["loss"] = _loss_fn()(h, _t(_need(g, "label")))
    res["loss"].backward()
    res["grads"] = {f"block{i}_grad_w": blocks[i].weight.grad for i in (1, 3, 6, 7)}
    res["grads"]["block0_grad_out"] = first.grad
    res["running"] = {i: blocks[i].neuron.running_mean.detach().clone() for i in (1, 3, 6, 7)}
    net.eval()
    with torch.no_grad():
        res["eval_out"] = net(x)
    return res


@pytest.fixture(scope="module")
def gesture_runs():
    if "gesture" not in CASES:
        pytest.skip(f"{PATH} has no gesture case")
    runs = {dtype: _run_gesture(dtype) for dtype in (torch.float32, torch.float64)}
    # float32 as a dense (BLAS/oneDNN) implementation such as lava's computes it: the zero-skipping
    # synapses sum their weight gradients in double, so their own float32 result is no measure of
    # how far a float32 reference can be off
    from snnstudy.model import blocks

    saved, blocks.SPARSE_MAX_RATE = blocks.SPARSE_MAX_RATE, -1.0
    try:
        runs["dense_f32"] = _run_gesture(torch.float32)
    finally:
        blocks.SPARSE_MAX_RATE = saved
    return runs


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_lava_gesture_forward_bit_exact(gesture_runs, dtype):
    g, res = "gesture", gesture_runs[dtype]
    for i, out in enumerate(res["outs"]):
        _assert_equal(f"gesture/block{i}_out", out, _need(g, f"block{i}_out").astype(np.float32))
    assert res["loss"].item() == pytest.approx(float(_need(g, "loss")), rel=1e-6, abs=1e-9), "gesture/loss"
    for i, rm in res["running"].items():
        torch.testing.assert_close(rm.double(), _t(_need(g, f"block{i}_running_mean"), torch.float64),
                                   rtol=1e-6, atol=1e-8, msg=f"gesture/block{i}_running_mean")
    _assert_equal("gesture/eval_out", res["eval_out"], _need(g, "eval_out"))


def _rel(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    a, b = a.double(), b.double().reshape(a.shape)
    return ((a - b).norm() / b.norm()).item(), ((a - b).abs().max() / b.abs().max()).item()


def test_lava_gesture_gradients(gesture_runs):
    """Every gradient within 1e-5 relative of lava's -- or, where float32 itself cannot resolve it,
    within twice float32's own spread.

    The first conv's weight gradient is a sum of ~20k products of positive spikes with a
    zero-mean (norm-centred) gradient, cancelling ~100x: our float32 and float64 results differ by
    ~1e-4 there, so lava's float32 value carries that error too and no reduction order other than
    lava's own could reproduce it to 1e-5. The float32-vs-float64 spread measures it, per array
    (float32 with the dense synapses: the zero-skipping ones sum in double, closer to float64).
    """
    g32, g64 = gesture_runs[torch.float32]["grads"], gesture_runs[torch.float64]["grads"]
    dense32 = gesture_runs["dense_f32"]["grads"]
    report = []
    for name in g32:
        ref = _t(_need("gesture", name), torch.float64)
        spread = _rel(dense32[name], g64[name])
        tol = [max(GRAD_RTOL, 2 * s) for s in spread]
        for dtype, grads in (("f32", g32), ("f64", g64)):
            err = _rel(grads[name], ref)
            report.append(f"{name} {dtype}: err {err[0]:.1e}/{err[1]:.1e}, tol {tol[0]:.1e}/{tol[1]:.1e}")
            assert err[0] < tol[0] and err[1] < tol[1], "\n".join(report)
    # the loosened bound must stay the exception: deeper layers are well conditioned
    strict = [n for n in g32 if _rel(dense32[n], g64[n])[0] < GRAD_RTOL]
    assert len(strict) >= len(g32) - 1, "\n".join(report)


def test_lava_oracle_readme_describes_the_file():
    """Guard against a mislabelled oracle: every case has the arrays the tests read."""
    assert SIMPLE_CASES, f"{PATH} has no block cases"
    for case in SIMPLE_CASES:
        for key in ("x", "w_raw", "current", "voltage", "out", "label", "loss", "grad_x"):
            _need(case, key)
    _params()
    _loss_fn()
