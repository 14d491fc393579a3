"""The UTD-MHAD depth recipe (+experiment=utd_depth): it composes, and its crop, time fit,
augmentation and spike cache do what they claim on real recordings of the release's training half."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED

from snnstudy import compose
from snnstudy.arms import ArmDataset, SpikeCache
from snnstudy.data import Recording
from snnstudy.data.readers import utd
from snnstudy.data.resize import crop_box, person_box
from snnstudy.encoding import DepthEncoder, augment_spikes, depth_to_spikes, fit_frame_times, resample_frames
from snnstudy.validate import validate

# The release's training half (subjects 1, 3, 5, 7); SNNSTUDY_UTD_MHAD_TRAIN points elsewhere (a worktree).
UTD = Path(os.environ.get("SNNSTUDY_UTD_MHAD_TRAIN", SHARED / "data" / "utd_mhad_train"))
needs_utd = pytest.mark.skipif(not (UTD / "a1_s1_t1_depth.mat").exists(),
                               reason=f"{UTD} (the UTD-MHAD training half) is not here")
FPS = 30.0


def _read(action: int, subject: int = 1, trial: int = 1) -> np.ndarray:
    return utd.read_depth_mat(UTD / f"a{action}_s{subject}_t{trial}_depth.mat", "d_depth")


def _rec(depth: np.ndarray, label: int = 0) -> Recording:
    t = np.round(np.arange(len(depth)) * 1e6 / FPS).astype(np.int64)
    return Recording(label, 1, 1, int(len(depth) * 1e6 / FPS), depth=depth, depth_t_us=t, fps=FPS)


def _moving(depth: np.ndarray, change_mm: float = 30.0) -> np.ndarray:
    """(F-1, H, W): where depth changed by at least change_mm between frames, both with a return."""
    d = depth.astype(np.float32)
    both = (d[1:] > 0) & (d[:-1] > 0)
    return both & (np.abs(d[1:] - d[:-1]) >= change_mm)


def _recipe(*extra):
    return compose.compose(["+experiment=utd_depth", f"data.root={UTD}", *extra])


def test_the_recipe_composes_and_validates():
    cfg = _recipe()
    validate(cfg)
    assert cfg.arm.name == "depth" and cfg.data.name == "utd_mhad"
    assert list(cfg.data.test_subjects) == [2, 4, 6, 8]
    assert list(cfg.data.val_subjects) == []  # all four training subjects train
    assert list(cfg.data.val_without_test) == [7]  # ... unless the test half is missing
    assert cfg.data.person_crop is True and list(cfg.data.resize) == list(cfg.encoding.depth.size)
    assert cfg.topology.input_pool == 1 and cfg.encoding.depth.timing == "start"
    assert cfg.encoding.cache_spikes is True
    assert 0 < cfg.encoding.augment.shift and "mirror" not in cfg.encoding.augment  # no class-swapping flip


@pytest.mark.parametrize("override, key", [("encoding.augment.shift=0.9", "encoding.augment.shift"),
                                           ("encoding.augment.drop=1", "encoding.augment.drop"),
                                           ("data.person_margin=2", "data.person_margin")])
def test_bad_recipe_values_stop_before_any_data_loads(override, key, tmp_path):
    from snnstudy.data import load_dataset
    from snnstudy.errors import ConfigError

    cfg = _recipe(override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)
        load_dataset(cfg.data, tmp_path)  # data keys are the source's: checked before anything is read


# --- crop ---------------------------------------------------------------------------------------


@needs_utd
@pytest.mark.parametrize("action", [1, 2, 3, 8, 11, 18, 22, 26])  # swipes, wave, draw_x/triangle, push, jog, lunge
def test_the_person_crop_keeps_the_moving_arm(action):
    depth = _read(action)
    aspect = 32 / 48
    x0, y0, w, h = person_box(depth, aspect, margin=0.1)
    assert abs(w / h - aspect) < 0.05
    assert w < depth.shape[2] / 2  # it does crop: the person fills far less than the frame
    moving = _moving(depth)
    ys, xs = np.nonzero(moving.any(axis=0))
    inside = (xs >= x0) & (xs < x0 + w) & (ys >= y0) & (ys < y0 + h)
    weight = moving.sum(axis=0)[ys, xs]
    assert weight[inside].sum() >= 0.99 * weight.sum()  # the arm's motion stays in the box
    crop = crop_box(depth, (x0, y0, w, h))
    assert crop.shape == (len(depth), h, w) and crop.dtype == depth.dtype
    assert _moving(crop).sum() >= 0.99 * moving.sum()


def test_crop_box_pads_outside_the_frame():
    depth = np.arange(2 * 4 * 5, dtype=np.uint16).reshape(2, 4, 5) + 1
    out = crop_box(depth, (-1, 2, 3, 4))
    assert out.shape == (2, 4, 3)
    assert (out[:, :, 0] == 0).all() and (out[:, 2:, :] == 0).all()
    np.testing.assert_array_equal(out[:, :2, 1:], depth[:, 2:4, 0:2])


# --- time fit -----------------------------------------------------------------------------------


def test_fit_frame_times_spread_any_length_over_the_window():
    for n in (41, 67, 125):
        t, step = fit_frame_times(n, 1500)
        assert len(t) == n and t[0] == 0 and t[-1] < 1500e3 and np.all(np.diff(t) > 0)
        assert step == pytest.approx(1500 / n)


def test_resample_frames_pick_the_window_s_worth_evenly_from_the_whole_recording():
    for n in (41, 67, 125):  # shorter and longer than 1.5 s at 30 fps
        idx = resample_frames(n, 1500, 30)
        assert len(idx) == 45 and idx[0] == 0 and np.all(np.diff(idx) >= 0) and idx[-1] < n
        assert idx[-1] >= n - 1 - n / 45  # reaches the end of the gesture
        assert len(np.unique(idx)) == min(n, 45)


@needs_utd
@pytest.mark.parametrize("timing", ["fit", "resample"])
def test_fitted_timing_covers_the_whole_gesture_short_or_long(timing):
    enc = DepthEncoder([32, 48], 10, 1500, timing=timing, polarity="frame_difference", min_change_mm=30)
    start = DepthEncoder([32, 48], 10, 1500, timing="start", polarity="frame_difference", min_change_mm=30)
    lengths = {}
    for action in (1, 21, 22):  # swipe_left, pickup_throw, jog: short to long recordings
        depth = _read(action)
        depth = crop_box(depth, person_box(depth, 32 / 48))
        lengths[action] = len(depth) / FPS
        x = enc(_rec(depth))
        assert x.shape == (2, 48, 32, 150)
        active = np.flatnonzero(x.sum(axis=(0, 1, 2)))
        # every frame pair makes spikes: they reach the first and the last tenth of the window
        assert active[0] < 15 and active[-1] >= 135
        cut = start(_rec(depth))
        if len(depth) / FPS > 1.6:  # from the start, the window cuts the rest of a long gesture
            assert cut.sum() < x.sum()
    assert min(lengths.values()) < 2.0 < max(lengths.values())


# --- augmentation -------------------------------------------------------------------------------


def _centre_x(x: np.ndarray) -> np.ndarray:
    """The spikes' mean column in each time bin that has any (NaN where none)."""
    per = x.sum(axis=(0, 1))  # (W, T)
    n = per.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.arange(per.shape[0])[:, None] * per).sum(axis=0) / n


@needs_utd
def test_augmentation_keeps_shape_and_never_swaps_swipe_left_and_right():
    enc = DepthEncoder([32, 48], 10, 1500, timing="fit", polarity="frame_difference", min_change_mm=30)
    rng = np.random.default_rng(0)
    for action in (1, 2):  # swipe_left, swipe_right: only the direction tells them apart
        x = enc(_rec(_read(action))).astype(np.uint8)
        c = _centre_x(x)
        ok = ~np.isnan(c)
        direction = np.sign(np.polyfit(np.flatnonzero(ok), c[ok], 1)[0])
        for _ in range(10):
            y = augment_spikes(x, rng, shift=0.1, scale=0.1, stretch=0.2, offset=0.1, drop=0.1)
            assert y.shape == x.shape and y.dtype == x.dtype
            assert set(np.unique(y)) <= {0, 1}
            cy = _centre_x(y)
            ok = ~np.isnan(cy)
            assert np.sign(np.polyfit(np.flatnonzero(ok), cy[ok], 1)[0]) == direction


def test_augmentation_off_is_the_identity_and_on_moves_spikes():
    rng = np.random.default_rng(1)
    x = (rng.random((2, 12, 10, 20)) < 0.2).astype(np.uint8)
    np.testing.assert_array_equal(augment_spikes(x, rng), x)
    moved = augment_spikes(x, np.random.default_rng(2), shift=0.3)
    assert not np.array_equal(moved, x)
    dropped = augment_spikes(x, np.random.default_rng(3), drop=0.5)
    assert dropped.sum() < 0.7 * x.sum() and np.all(dropped <= x)


# --- spike cache --------------------------------------------------------------------------------


class _Counting:
    deterministic = True
    size = (8, 6)

    def __init__(self):
        self.calls = 0

    def __call__(self, rec):
        self.calls += 1
        return depth_to_spikes(rec.depth, rec.depth_t_us, rec.fps, self.size, 10, 300)


def test_the_spike_cache_encodes_once_and_gives_the_same_spikes():
    rng = np.random.default_rng(0)
    recs = [_rec(rng.integers(1000, 3000, (9, 12, 16)).astype(np.uint16), label=k) for k in range(3)]
    enc, plain = _Counting(), _Counting()
    cached, fresh = ArmDataset(recs, [enc], cache=SpikeCache()), ArmDataset(recs, [plain])
    for _epoch in range(3):
        for i in range(len(recs)):
            a, b = cached[i], fresh[i]
            assert torch.equal(a[0], b[0]) and a[0].dtype == torch.uint8 and int(a[1]) == i
    assert enc.calls == len(recs) and plain.calls == 3 * len(recs)


def test_the_spike_cache_stops_at_its_limit_and_the_rest_are_encoded_every_epoch(caplog):
    rng = np.random.default_rng(0)
    recs = [_rec(rng.integers(1000, 3000, (9, 12, 16)).astype(np.uint16), label=k) for k in range(3)]
    one = np.packbits(np.minimum(_Counting()(recs[0]), 1).astype(np.uint8).reshape(-1)).nbytes
    enc = _Counting()
    cache = SpikeCache(limit_mib=1.5 * one / 2**20)  # room for one sample, not two
    ds = ArmDataset(recs, [enc], cache=cache)
    with caplog.at_level("WARNING"):
        for _epoch in range(2):
            for i in range(len(recs)):
                ds[i]
    assert len(cache.store) == 1 and cache.used == one
    assert enc.calls == 1 + 2 * (len(recs) - 1)
    assert sum("cache_spikes_mib" in r.getMessage() for r in caplog.records) == 1


# --- a smoke run on two training subjects -------------------------------------------------------


@needs_utd
def test_a_smoke_run_trains_on_two_subjects_and_says_the_test_half_is_missing(tmp_path, capsys):
    from snnstudy.job import run

    root = tmp_path / "utd"
    root.mkdir()
    for a in (1, 2, 3):
        for s in (1, 3, 5):
            (root / f"a{a}_s{s}_t1_depth.mat").symlink_to(UTD / f"a{a}_s{s}_t1_depth.mat")
    cfg = compose.compose([
        "+experiment=utd_depth", f"data.root={root}", "data.val_without_test=[5]",
        "data.actions=[swipe_left,swipe_right,wave]", f"cache_dir={tmp_path / 'cache'}",
        "train.epochs=1", "encoding.sample_ms=200", "train.latency_samples=1",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"tracking.artifact_root={tmp_path}/mlruns",
        "tracking.log_model=false",
    ])
    out = run(cfg, output_dir=tmp_path / "run", progress=False)
    printed = capsys.readouterr().out
    assert "test subjects [2, 4, 6, 8] are missing" in printed
    assert "test/accuracy" not in out and 0.0 <= out["val/accuracy"] <= 1.0
    assert len(out["history"]) == 1
