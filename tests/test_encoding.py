"""Exact-value checks of the spike encoders against the paper's TTFS formula."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snnstudy.data.types import EVENT_DTYPE
from snnstudy.encoding import (
    depth_to_spikes,
    depth_ttfs_times,
    downsample_depth,
    events_to_spikes,
)

FPS = 30.0
T_S = 1.0 / FPS


def make_events(rows):
    """rows: iterable of (x, y, t_us, p)."""
    return np.array([tuple(r) for r in rows], dtype=EVENT_DTYPE)


def spikes_of(out):
    """Sorted list of (c, y, x, t) of non-zero cells, for exact comparisons."""
    return sorted(tuple(int(v) for v in idx) for idx in zip(*np.nonzero(out), strict=True))


# 2x2 frame: depths 1000, 2000 / 4000, 0 (mm)
BASE = np.array([[1000, 2000], [4000, 0]], dtype=np.uint16)


def depth_single(frame=BASE, **kw):
    kw.setdefault("polarity", "none")
    kw.setdefault("dt_ms", 1.0)
    kw.setdefault("sample_ms", 100.0)
    return depth_to_spikes(frame[None], np.array([0]), FPS, (2, 2), **kw)


# ------------------------------------------------------------------- depth_ttfs_times


def test_ttfs_times_linear_paper_formula():
    t = depth_ttfs_times(BASE[None].astype(float), np.array([4000.0]), T_S)
    expected = np.array([[[0.75 * T_S, 0.5 * T_S], [0.0, np.nan]]])
    np.testing.assert_allclose(t, expected, rtol=0, atol=1e-15, equal_nan=True)


def test_ttfs_times_near_first_and_log():
    d = BASE.astype(float)
    near = depth_ttfs_times(d, 4000.0, T_S, ordering="near_first")
    np.testing.assert_allclose(near, [[0.25 * T_S, 0.5 * T_S], [T_S, np.nan]], atol=1e-15, equal_nan=True)
    log = depth_ttfs_times(d, 4000.0, T_S, transform="log")
    L = math.log1p(4000.0)
    exp_log = [[(1 - math.log1p(1000) / L) * T_S, (1 - math.log1p(2000) / L) * T_S], [0.0, np.nan]]
    np.testing.assert_allclose(log, exp_log, atol=1e-15, equal_nan=True)
    log_near = depth_ttfs_times(d, 4000.0, T_S, transform="log", ordering="near_first")
    np.testing.assert_allclose(
        log_near,
        [[math.log1p(1000) / L * T_S, math.log1p(2000) / L * T_S], [T_S, np.nan]],
        atol=1e-15,
        equal_nan=True,
    )


def test_ttfs_times_clip_and_invalid_dmax():
    t = depth_ttfs_times(np.array([[[5000.0, 2000.0]]]), np.array([4000.0]), T_S)
    np.testing.assert_allclose(t, [[[0.0, 0.5 * T_S]]], atol=1e-15)
    assert np.isnan(depth_ttfs_times(np.array([[[10.0]]]), np.array([0.0]), T_S)).all()


# ------------------------------------------------------------------- depth_to_spikes


def test_depth_linear_paper_bins():
    out = depth_single()
    assert out.shape == (1, 2, 2, 100) and out.dtype == np.float32
    # 1000 -> 25 ms, 2000 -> 16.67 ms, 4000 (=d_max) -> 0 ms, 0 -> no spike
    assert spikes_of(out) == [(0, 0, 0, 25), (0, 0, 1, 16), (0, 1, 0, 0)]


def test_depth_near_first_last_bin_does_not_overflow():
    out = depth_single(ordering="near_first")
    # 1000 -> 8.33 ms, 2000 -> 16.67 ms, 4000 -> exactly T_s=33.33 ms -> kept in bin 33
    assert spikes_of(out) == [(0, 0, 0, 8), (0, 0, 1, 16), (0, 1, 0, 33)]


def test_depth_near_first_exact_window_end_stays_in_window():
    # window 10 ms, dt 1 ms: t_s == T_s would be bin 10 (next frame's window); must be bin 9
    frame = np.array([[4000, 2000]], dtype=np.uint16)
    out = depth_to_spikes(
        frame[None],
        np.array([0]),
        FPS,
        (2, 1),
        1.0,
        50.0,
        ordering="near_first",
        polarity="none",
        window_ms=10.0,
    )
    assert spikes_of(out) == [(0, 0, 0, 9), (0, 0, 1, 5)]


def test_depth_log_bins():
    out = depth_single(transform="log")
    L = math.log1p(4000)
    b1000 = math.floor((1 - math.log1p(1000) / L) * T_S * 1000)
    b2000 = math.floor((1 - math.log1p(2000) / L) * T_S * 1000)
    assert (b1000, b2000) == (5, 2)
    assert spikes_of(out) == [(0, 0, 0, b1000), (0, 0, 1, b2000), (0, 1, 0, 0)]


def test_depth_fixed_dmax():
    frame = np.array([[1000, 2000], [6000, 0]], dtype=np.uint16)
    out = depth_single(frame, d_max="fixed", d_max_mm=8000.0)
    # (1 - 1/8) * 33.33 = 29.17, (1 - 2/8) * 33.33 = 25, (1 - 6/8) * 33.33 = 8.33
    assert spikes_of(out) == [(0, 0, 0, 29), (0, 0, 1, 25), (0, 1, 0, 8)]
    # frame mode on the same frame uses its own max (6000)
    out = depth_single(frame, d_max="frame")
    # (1 - 1/6) * 33.33 = 27.78, (1 - 2/6) * 33.33 = 22.22, 0
    assert spikes_of(out) == [(0, 0, 0, 27), (0, 0, 1, 22), (0, 1, 0, 0)]


def test_depth_fixed_dmax_clips_far_pixels():
    frame = np.array([[5000, 2000]], dtype=np.uint16)
    out = depth_to_spikes(
        frame[None],
        np.array([0]),
        FPS,
        (2, 1),
        1.0,
        40.0,
        d_max="fixed",
        d_max_mm=4000.0,
        polarity="none",
    )
    assert spikes_of(out) == [(0, 0, 0, 0), (0, 0, 1, 16)]


def test_depth_successive_windows_and_one_spike_per_window():
    frames = np.stack([BASE] * 3)
    t_us = np.array([0, 34000, 68000])  # ms-aligned starts so windows do not share a bin
    out = depth_to_spikes(frames, t_us, FPS, (2, 2), 1.0, 110.0, polarity="none")
    expected = []
    for tk in t_us:
        for (y, x), ts in {(0, 0): 0.75, (0, 1): 0.5, (1, 0): 0.0}.items():
            expected.append((0, y, x, math.floor((tk + ts * 1e6 / FPS) / 1000 + 1e-9)))
    assert spikes_of(out) == sorted(expected)
    # exactly one spike per valid pixel inside each frame window [t_k, t_k + T_s)
    for tk in t_us:
        lo, hi = math.floor(tk / 1000), math.ceil((tk + 1e6 / FPS) / 1000)
        win = out[0, :, :, lo:hi].sum(axis=-1)
        np.testing.assert_array_equal(win, [[1, 1], [1, 0]])


def test_depth_zero_never_spikes_in_any_mode():
    frames = np.array(
        [[[0, 1000], [3000, 0]], [[0, 2000], [1000, 0]], [[0, 0], [0, 0]], [[0, 1500], [0, 0]]],
        dtype=np.uint16,
    )
    t_us = np.arange(4) * 34000
    for transform in ("linear", "log"):
        for ordering in ("paper", "near_first"):
            for dmode in ("frame", "fixed"):
                for pol in ("none", "frame_difference"):
                    out = depth_to_spikes(
                        frames,
                        t_us,
                        FPS,
                        (2, 2),
                        1.0,
                        150.0,
                        transform=transform,
                        ordering=ordering,
                        d_max=dmode,
                        polarity=pol,
                        min_change_mm=0.0,
                    )
                    # pixel (0,0) and (1,1) are always 0
                    assert out[:, 0, 0].sum() == 0 and out[:, 1, 1].sum() == 0
                    # frame 2 is empty: nothing in its window [68, 101.3) ms
                    assert out[..., 68:102].sum() == 0
                    assert out.sum() > 0


def test_depth_frame_difference_polarity():
    f0 = np.array([[1000, 2000], [3000, 1000]], dtype=np.uint16)
    # +500 (ON), -1000 (OFF), +10 (below min_change), becomes invalid
    f1 = np.array([[1500, 1000], [3010, 0]], dtype=np.uint16)
    out = depth_to_spikes(
        np.stack([f0, f1]),
        np.array([0, 33333]),
        FPS,
        (2, 2),
        1.0,
        100.0,
        polarity="frame_difference",
        min_change_mm=20.0,
    )
    assert out.shape == (2, 2, 2, 100)
    # frame 1: d_max = 3010, times from its own depth, window starts at 33.333 ms
    b_on = math.floor(33.333 + (1 - 1500 / 3010) * T_S * 1000)
    b_off = math.floor(33.333 + (1 - 1000 / 3010) * T_S * 1000)
    assert (b_on, b_off) == (50, 55)
    assert spikes_of(out) == [(0, 0, 1, b_off), (1, 0, 0, b_on)]


def test_depth_frame_difference_min_change_threshold():
    f0 = np.array([[1000, 1000]], dtype=np.uint16)
    f1 = np.array([[1020, 981]], dtype=np.uint16)  # +20 reaches threshold, -19 does not
    out = depth_to_spikes(
        np.stack([f0, f1]),
        np.array([0, 33333]),
        FPS,
        (2, 1),
        1.0,
        100.0,
        min_change_mm=20.0,
    )
    assert out[1, 0, 0].sum() == 1 and out[0, 0, 1].sum() == 0 and out.sum() == 1
    out = depth_to_spikes(
        np.stack([f0, f1]),
        np.array([0, 33333]),
        FPS,
        (2, 1),
        1.0,
        100.0,
        min_change_mm=19.0,
    )
    assert out[1, 0, 0].sum() == 1 and out[0, 0, 1].sum() == 1 and out.sum() == 2


def test_depth_frame_difference_first_frame_silent():
    out = depth_single(polarity="frame_difference")
    assert out.shape == (2, 2, 2, 100) and out.sum() == 0


def test_depth_frame_difference_reference_before_window():
    f0 = np.array([[1000]], dtype=np.uint16)
    f1 = np.array([[2000]], dtype=np.uint16)
    # window starts at frame 1; frame 0 is still the reference -> ON spike at t_s = 0
    out = depth_to_spikes(
        np.stack([f0, f1]),
        np.array([0, 33333]),
        FPS,
        (1, 1),
        1.0,
        50.0,
        t0_us=33333,
    )
    assert spikes_of(out) == [(1, 0, 0, 0)]


def test_depth_frames_outside_window_ignored():
    frames = np.stack([BASE] * 4)
    t_us = np.array([0, 33333, 66667, 100000])
    out = depth_to_spikes(frames, t_us, FPS, (2, 2), 1.0, 40.0, t0_us=33333, polarity="none")
    # frames 1 and 2 start inside [t0, t0 + 40 ms); frame 2 (relative 33.33 ms) spikes at
    # 33.33 + {0, 16.67, 25} ms, of which only bin 33 fits in T = 40
    assert spikes_of(out) == sorted([(0, 0, 0, 25), (0, 0, 1, 16), (0, 1, 0, 0), (0, 1, 0, 33)])
    out = depth_to_spikes(frames, t_us, FPS, (2, 2), 1.0, 30.0, t0_us=40000, polarity="none")
    # frame 2 at relative 26.667 ms is the only one; spikes at 26.67 (bin 26), 43.3, 51.7 dropped
    assert spikes_of(out) == [(0, 1, 0, 26)]


def test_downsample_depth_averages_valid_only():
    frame = np.array(
        [[1000, 3000, 0, 0], [0, 0, 0, 0], [500, 500, 100, 0], [500, 500, 0, 0]], dtype=np.uint16
    )
    small = downsample_depth(frame[None], (2, 2))
    np.testing.assert_array_equal(small[0], [[2000.0, 0.0], [500.0, 100.0]])


def test_downsample_depth_non_integer_ratio():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 4000, size=(2, 120, 160)).astype(np.uint16)
    frames[:, :10, :10] = 0
    small = downsample_depth(frames, (64, 48))
    assert small.shape == (2, 48, 64)
    rows = np.arange(120) * 48 // 120
    cols = np.arange(160) * 64 // 160
    for f in range(2):
        for oy, ox in [(0, 0), (1, 3), (20, 33), (47, 63)]:
            block = frames[f][np.ix_(rows == oy, cols == ox)].astype(float)
            valid = block[block > 0]
            exp = valid.mean() if valid.size else 0.0
            assert small[f, oy, ox] == pytest.approx(exp, rel=1e-6)
    assert small[0, 0, 0] == 0.0  # block fully inside the zeroed corner


def test_depth_resize_then_encode():
    frame = np.array([[1000, 3000, 4000, 0], [0, 0, 4000, 0]], dtype=np.uint16)
    out = depth_to_spikes(frame[None], np.array([0]), FPS, (2, 1), 1.0, 40.0, polarity="none")
    # blocks: mean(1000, 3000) = 2000, mean(4000, 4000) = 4000 -> d_max = 4000
    assert out.shape == (1, 1, 2, 40)
    assert spikes_of(out) == [(0, 0, 0, 16), (0, 0, 1, 0)]


def test_depth_errors():
    f = BASE[None]
    t = np.array([0])
    good = dict(fps=FPS, size=(2, 2), dt_ms=1.0, sample_ms=50.0)
    for key, val in [
        ("transform", "sqrt"),
        ("ordering", "far"),
        ("d_max", "max"),
        ("polarity", "on_off"),
    ]:
        with pytest.raises(ValueError, match=key):
            depth_to_spikes(f, t, **good, **{key: val})
    with pytest.raises(ValueError, match="shape"):
        depth_to_spikes(BASE, t, **good)
    with pytest.raises(ValueError, match="dtype"):
        depth_to_spikes(f.astype(bool), t, **good)
    with pytest.raises(ValueError, match="frame_t_us"):
        depth_to_spikes(f, np.array([0, 1]), **good)
    with pytest.raises(ValueError, match="fps"):
        depth_to_spikes(f, t, **{**good, "fps": 0})
    with pytest.raises(ValueError, match="dt_ms"):
        depth_to_spikes(f, t, **{**good, "dt_ms": -1})
    with pytest.raises(ValueError, match="sample_ms"):
        depth_to_spikes(f, t, **{**good, "sample_ms": 0.5})


# ------------------------------------------------------------------- events_to_spikes


def test_events_binning_and_channel_order():
    ev = make_events([(0, 0, 0, 1), (1, 0, 999, 0), (1, 1, 1000, 1), (0, 1, 4999, 0)])
    out = events_to_spikes(ev, (2, 2), (2, 2), dt_ms=1.0, sample_ms=5.0)
    assert out.shape == (2, 2, 2, 5) and out.dtype == np.float32
    # channel 0 = OFF (p=0), channel 1 = ON (p=1); layout (C, H, W, T)
    assert spikes_of(out) == [(0, 0, 1, 0), (0, 1, 0, 4), (1, 0, 0, 0), (1, 1, 1, 1)]


def test_events_window_cropping_with_t0():
    ev = make_events([(0, 0, 999, 1), (0, 0, 1000, 1), (0, 0, 2500, 0), (0, 0, 3000, 1)])
    out = events_to_spikes(ev, (1, 1), (1, 1), dt_ms=1.0, sample_ms=2.0, t0_us=1000)
    assert spikes_of(out) == [(0, 0, 0, 1), (1, 0, 0, 0)]


def test_events_binary_vs_count():
    ev = make_events([(3, 2, 10, 1)] * 3 + [(3, 2, 20, 0)])
    b = events_to_spikes(ev, (4, 4), (4, 4), 1.0, 1.0)
    c = events_to_spikes(ev, (4, 4), (4, 4), 1.0, 1.0, accumulate="count")
    assert b[1, 2, 3, 0] == 1 and b[0, 2, 3, 0] == 1 and b.sum() == 2
    assert c[1, 2, 3, 0] == 3 and c[0, 2, 3, 0] == 1 and c.sum() == 4


def test_events_downsampling_integer_and_non_integer():
    ev = make_events([(127, 127, 0, 1), (1, 0, 0, 1), (2, 3, 0, 1)])
    out = events_to_spikes(ev, (128, 128), (64, 64), 1.0, 1.0, accumulate="count")
    assert spikes_of(out) == [(1, 0, 0, 0), (1, 1, 1, 0), (1, 63, 63, 0)]
    # 10 -> 4 wide, 5 -> 3 high: x' = x*4//10, y' = y*3//5
    ev = make_events([(9, 4, 0, 0), (2, 1, 0, 0), (3, 2, 0, 0), (5, 3, 0, 0)])
    out = events_to_spikes(ev, (10, 5), (4, 3), 1.0, 1.0)
    assert out.shape == (2, 3, 4, 1)
    assert spikes_of(out) == [(0, 0, 0, 0), (0, 1, 1, 0), (0, 1, 2, 0), (0, 2, 3, 0)]


def test_events_bins_dropped_beyond_T():
    # T = round(1.5/1) = 2 bins but the window is 1.5 ms: event at 1.6 ms dropped, 1.4 ms kept
    ev = make_events([(0, 0, 1400, 1), (0, 0, 1600, 1)])
    out = events_to_spikes(ev, (1, 1), (1, 1), 1.0, 1.5)
    assert spikes_of(out) == [(1, 0, 0, 1)]


def test_events_empty():
    out = events_to_spikes(np.zeros(0, dtype=EVENT_DTYPE), (4, 4), (2, 2), 10.0, 100.0)
    assert out.shape == (2, 2, 2, 10) and out.sum() == 0


def test_events_errors():
    ev = make_events([(0, 0, 0, 1)])
    with pytest.raises(ValueError, match="accumulate"):
        events_to_spikes(ev, (2, 2), (2, 2), 1.0, 5.0, accumulate="sum")
    with pytest.raises(ValueError, match="dt_ms"):
        events_to_spikes(ev, (2, 2), (2, 2), 0.0, 5.0)
    with pytest.raises(ValueError, match="sample_ms"):
        events_to_spikes(ev, (2, 2), (2, 2), 10.0, 5.0)
    bad = make_events([(5, 0, 0, 1)])
    with pytest.raises(ValueError, match=r"max x=5.*\(2, 2\)"):
        events_to_spikes(bad, (2, 2), (2, 2), 1.0, 5.0)
    bad = make_events([(0, 2, 0, 1)])
    with pytest.raises(ValueError, match=r"max y=2"):
        events_to_spikes(bad, (2, 2), (2, 2), 1.0, 5.0)


def test_depth_exact_bin_edge_not_lost_to_rounding():
    # (1 - 1600/4000) / 30 s = 20 ms exactly, but float math gives 19.999999999999996 ms
    frame = np.array([[1600, 4000]], dtype=np.uint16)
    out = depth_to_spikes(frame[None], np.array([0]), FPS, (2, 1), 1.0, 40.0, polarity="none")
    assert spikes_of(out) == [(0, 0, 0, 20), (0, 0, 1, 0)]
    # near_first: 12/40 / 30 s = 10 ms exactly (float: 9.999999999999998 ms)
    frame = np.array([[12, 40]], dtype=np.uint16)
    out = depth_to_spikes(
        frame[None],
        np.array([0]),
        FPS,
        (2, 1),
        1.0,
        40.0,
        polarity="none",
        ordering="near_first",
    )
    assert spikes_of(out) == [(0, 0, 0, 10), (0, 0, 1, 33)]


# ------------------------------------------------------------------- against slow references


def reference_depth(
    frames,
    t_us,
    fps,
    dt_ms,
    sample_ms,
    t0_us,
    transform,
    ordering,
    dmode,
    d_max_mm,
    polarity,
    min_change,
    window_ms=None,
):
    """Per-pixel loop in exact rational arithmetic (float only for the log)."""
    from fractions import Fraction as Fr

    n_f, h, w = frames.shape
    n_bins = round(sample_ms / dt_ms)
    out = np.zeros((1 if polarity == "none" else 2, h, w, n_bins), dtype=np.float32)
    win = Fr(1) / Fr(fps) if window_ms is None else Fr(window_ms) / 1000
    dt = Fr(dt_ms) / 1000
    for k in range(n_f):
        rel = Fr(int(t_us[k]) - t0_us, 10**6)
        if not (0 <= rel < Fr(sample_ms) / 1000):
            continue
        dm = Fr(int(frames[k].max())) if dmode == "frame" else Fr(d_max_mm)
        for y in range(h):
            for x in range(w):
                d = int(frames[k, y, x])
                if d == 0 or dm == 0:
                    continue
                ch = 0
                if polarity == "frame_difference":
                    p = int(frames[k - 1, y, x]) if k > 0 else 0
                    if p == 0:
                        continue
                    if d > p and d - p >= min_change:
                        ch = 1
                    elif d < p and p - d >= min_change:
                        ch = 0
                    else:
                        continue
                dd = min(Fr(d), dm)
                if transform == "linear":
                    r = dd / dm
                else:
                    r = Fr(math.log1p(dd) / math.log1p(dm))
                ts = (1 - r) * win if ordering == "paper" else r * win
                b = min(math.floor((rel + ts) / dt), math.ceil((rel + win) / dt) - 1)
                if 0 <= b < n_bins:
                    out[ch, y, x, b] = 1.0
    return out


@pytest.mark.parametrize("seed", range(40))
def test_depth_matches_reference_loop(seed):
    rng = np.random.default_rng(seed)
    n_f, h, w = int(rng.integers(1, 7)), int(rng.integers(1, 5)), int(rng.integers(1, 6))
    frames = rng.integers(0, 5000, size=(n_f, h, w)).astype(np.uint16)
    frames[rng.random(frames.shape) < 0.2] = 0
    if seed % 5 == 0:  # many small changes to exercise the min_change threshold
        frames = (frames[:1] + rng.integers(-40, 41, size=(n_f, h, w))).clip(0).astype(np.uint16)
    fps = float(rng.choice([15.0, 25.0, 30.0, 90.0]))
    dt_ms = float(rng.choice([0.5, 1.0, 2.0, 10.0]))
    t_us = np.sort(rng.integers(0, 120_000, n_f))
    if seed % 3 == 0:
        t_us = np.round(np.arange(n_f) * 1e6 / fps).astype(np.int64)
    kw = dict(
        t0_us=int(rng.choice([0, 10_000, 33_333])),
        transform=str(rng.choice(["linear", "log"])),
        ordering=str(rng.choice(["paper", "near_first"])),
        d_max=str(rng.choice(["frame", "fixed"])),
        d_max_mm=4000.0,
        polarity=str(rng.choice(["none", "frame_difference"])),
        min_change_mm=float(rng.choice([0.0, 20.0])),
        window_ms=None if seed % 4 else float(rng.choice([5.0, 50.0])),
    )
    sample_ms = float(rng.choice([40.0, 100.0, 150.0]))
    got = depth_to_spikes(frames, t_us, fps, (w, h), dt_ms, sample_ms, **kw)
    exp = reference_depth(
        frames,
        t_us,
        fps,
        dt_ms,
        sample_ms,
        kw["t0_us"],
        kw["transform"],
        kw["ordering"],
        kw["d_max"],
        kw["d_max_mm"],
        kw["polarity"],
        kw["min_change_mm"],
        kw["window_ms"],
    )
    assert got.shape == exp.shape
    assert spikes_of(got) == spikes_of(exp)


@pytest.mark.parametrize("seed", range(10))
def test_events_match_reference_loop(seed):
    rng = np.random.default_rng(100 + seed)
    sw, sh = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    ow, oh = int(rng.integers(1, sw + 1)), int(rng.integers(1, sh + 1))
    n = 300
    ev = np.zeros(n, dtype=EVENT_DTYPE)
    ev["x"], ev["y"] = rng.integers(0, sw, n), rng.integers(0, sh, n)
    ev["t"], ev["p"] = rng.integers(-5000, 60_000, n), rng.integers(0, 2, n)
    dt_ms, sample_ms, t0 = float(rng.choice([1.0, 2.5, 10.0])), 42.0, int(rng.integers(0, 5000))
    got = events_to_spikes(ev, (sw, sh), (ow, oh), dt_ms, sample_ms, t0, accumulate="count")
    n_bins = round(sample_ms / dt_ms)
    exp = np.zeros((2, oh, ow, n_bins), dtype=np.float32)
    for e in ev:
        rel = int(e["t"]) - t0
        if 0 <= rel < sample_ms * 1000:
            b = int(rel // (dt_ms * 1000))
            if b < n_bins:
                exp[int(e["p"]), int(e["y"]) * oh // sh, int(e["x"]) * ow // sw, b] += 1
    np.testing.assert_array_equal(got, exp)
    np.testing.assert_array_equal(
        events_to_spikes(ev, (sw, sh), (ow, oh), dt_ms, sample_ms, t0), np.minimum(exp, 1)
    )
