"""Depth frames to spikes by time-to-first-spike coding inside each frame's time window (the
paper's t_s = (1 - d/d_max) / fps, a log variant, polarity from frame differences), and where
the frames sit in the sample window."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from snnstudy.data.resize import downsample_depth
from snnstudy.errors import ConfigError

from .checks import (
    _D_MAX_MODES,
    _EPS_BINS,
    _ORDERINGS,
    _POLARITIES,
    _TRANSFORMS,
    _check_choice,
    _check_grid,
    _check_positive,
    _check_size,
)


def depth_ttfs_times(
    depth: np.ndarray,
    d_max,
    window_s: float,
    transform: str = "linear",
    ordering: str = "paper",
) -> np.ndarray:
    """TTFS spike time in seconds after the frame start for every pixel (NaN = no spike).

    Paper (linear): ``t_s = (1 - d / d_max) * T_s``, far pixels first; "near_first" mirrors it
    to ``(d / d_max) * T_s``; "log" replaces the ratio by ``log1p(d) / log1p(d_max)``. ``d`` is
    clipped to [0, d_max] so every time lies in [0, T_s]. ``d_max`` is a scalar, one value
    per frame (shape (F,)) for (F, H, W) input, or any array broadcastable to ``depth``.
    Zero (no return), negative or NaN depth never spikes, nor does anything when d_max <= 0.
    """
    _check_choice("transform", transform, _TRANSFORMS)
    _check_choice("ordering", ordering, _ORDERINGS)
    window_s = _check_positive("window_s", window_s)
    t = np.array(depth, dtype=np.float64)  # own copy, worked on in place
    d_max = np.asarray(d_max, dtype=np.float64)
    if d_max.ndim == 1 and t.ndim == 3:
        if d_max.shape[0] != t.shape[0]:
            raise ValueError(f"d_max has {d_max.shape[0]} values but depth has {t.shape[0]} frames")
        d_max = d_max[:, None, None]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        no_spike = ~(t > 0)  # zero (no return), negative and NaN depth never spike
        usable_max = np.isfinite(d_max) & (d_max > 0)
        if not np.all(usable_max):
            no_spike = no_spike | ~usable_max
        np.minimum(t, d_max, out=t)  # the lower clip at 0 is moot: t <= 0 becomes NaN
        if transform == "log":
            np.log1p(t, out=t)
            scale = window_s / np.log1p(d_max)
        else:
            scale = window_s / d_max
        if ordering == "paper":  # (1 - r) * T_s, folded into one multiply-add
            t *= -scale
            t += window_s
        else:
            t *= scale
        t[no_spike] = np.nan
    return t


def depth_to_spikes(
    frames: np.ndarray,
    frame_t_us: np.ndarray,
    fps: float,
    size: tuple[int, int],
    dt_ms: float,
    sample_ms: float,
    t0_us: int = 0,
    transform: str = "linear",
    ordering: str = "paper",
    d_max: str = "frame",
    d_max_mm: float = 4000.0,
    polarity: str = "frame_difference",
    min_change_mm: float = 20.0,
    window_ms: float | None = None,
) -> np.ndarray:
    """TTFS-encode depth frames into a (C, H', W', T) spike tensor.

    Each frame k whose start ``t_k`` lies in [t0, t0 + sample) owns the window
    [t_k, t_k + T_s) with ``T_s = 1 / fps`` (or ``window_ms``); each valid pixel spikes at most
    once in it, at ``t_k + t_s`` from :func:`depth_ttfs_times` on the resized frame. A spike
    at exactly ``T_s`` is kept in the last bin of that window rather than leaking into the next.

    polarity="none" gives one channel. polarity="frame_difference" gives [OFF, ON]: ON where
    depth grew by >= ``min_change_mm`` since frame k-1, OFF where it shrank by as much (the
    paper's excitatory/inhibitory split); pixels without return in either frame stay silent.
    Frame k-1 may lie before t0 (it is only a reference); frame 0 of the array has none and
    emits nothing. Several spikes of one pixel in one bin (windows shorter than dt) count as 1.
    """
    n_bins, window_s, d_max_mm, min_change_mm = _check_options(
        transform, ordering, d_max, polarity, dt_ms, sample_ms, fps, window_ms, d_max_mm, min_change_mm)
    out_w, out_h = _check_size("size", size)
    frames, frame_t_us = _check_frames(frames, frame_t_us)

    n_ch = 1 if polarity == "none" else 2
    dt_us = float(dt_ms) * 1e3
    rel_us = frame_t_us.astype(np.float64) - float(t0_us)
    in_win = np.flatnonzero((rel_us >= 0) & (rel_us < float(sample_ms) * 1e3))
    if in_win.size == 0:
        return np.zeros((n_ch, out_h, out_w, n_bins), dtype=np.float32)
    lo, hi = int(in_win[0]), int(in_win[-1]) + 1  # contiguous: frame times are sorted

    # Resize only what is needed: the frames in the window plus the reference frame before.
    first = lo - 1 if (polarity == "frame_difference" and lo > 0) else lo
    used = frames[first:hi]
    if not np.issubdtype(used.dtype, np.unsignedinteger):
        if not np.all(np.isfinite(used)) or used.min() < 0:
            raise ValueError("frames must be finite and non-negative (0 = no return)")
    depth = downsample_depth(used, (out_w, out_h))

    # Work pixel-major (H', W', F): the final scatter then writes each pixel's spikes at
    # increasing addresses of the time-last output instead of sweeping it once per frame.
    n_frames = hi - lo
    depth = np.ascontiguousarray(depth.transpose(1, 2, 0))
    cur = depth[:, :, lo - first :]
    if d_max == "frame":
        dmax = cur.reshape(-1, n_frames).max(axis=0)  # 0 for empty frames -> no spikes
    else:
        dmax = np.full(n_frames, d_max_mm)
    t_s = depth_ttfs_times(cur, dmax.reshape(1, 1, n_frames), window_s, transform, ordering)

    b, in_grid = _spike_bins(t_s, rel_us[lo:hi].reshape(1, 1, n_frames) / dt_us, window_s, dt_us, n_bins)

    # Scatter through flat indices: flatnonzero + take is several times faster than boolean
    # indexing of the 3-D arrays, and there are no python loops over pixels.
    plane = out_h * out_w * n_bins
    b += (np.arange(out_h * out_w, dtype=np.float64) * n_bins).reshape(out_h, out_w, 1)
    pos = b.reshape(-1)
    if polarity == "none":
        hits = [(0, np.flatnonzero(in_grid))]
    else:
        prev = (np.concatenate([np.zeros_like(cur[:, :, :1]), cur[:, :, :-1]], axis=2) if first == lo
                else depth[:, :, :-1])  # frame 0 of the recording has no reference frame
        hits = _polarity_hits(cur, prev, in_grid, min_change_mm)
    out = np.zeros(n_ch * plane, dtype=np.float32)
    for ch, idx in hits:
        out[pos.take(idx).astype(np.int64) + ch * plane] = 1.0
    return out.reshape(n_ch, out_h, out_w, n_bins)


def _check_options(transform, ordering, d_max, polarity, dt_ms, sample_ms, fps, window_ms, d_max_mm, min_change_mm):
    """The options of ``depth_to_spikes`` checked: (bins, window in s, d_max_mm, min_change_mm)."""
    _check_choice("transform", transform, _TRANSFORMS)
    _check_choice("ordering", ordering, _ORDERINGS)
    _check_choice("d_max", d_max, _D_MAX_MODES)
    _check_choice("polarity", polarity, _POLARITIES)
    n_bins = _check_grid(dt_ms, sample_ms)
    fps = _check_positive("fps", fps)
    window_s = 1.0 / fps if window_ms is None else _check_positive("window_ms", window_ms) / 1e3
    if d_max == "fixed":
        d_max_mm = _check_positive("d_max_mm", d_max_mm)
    min_change_mm = float(min_change_mm)
    if not np.isfinite(min_change_mm) or min_change_mm < 0:
        raise ValueError(f"min_change_mm must be >= 0, got {min_change_mm!r}")
    return n_bins, window_s, d_max_mm, min_change_mm


def _check_frames(frames, frame_t_us) -> tuple[np.ndarray, np.ndarray]:
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must have shape (F, H, W), got shape {frames.shape}")
    if frames.dtype == np.bool_ or not (
        np.issubdtype(frames.dtype, np.integer) or np.issubdtype(frames.dtype, np.floating)
    ):
        raise ValueError(f"frames must hold depth in millimetres (uint16 expected), got dtype {frames.dtype}")
    frame_t_us = np.asarray(frame_t_us)
    if frame_t_us.shape != (frames.shape[0],):
        raise ValueError(
            f"frame_t_us must have shape ({frames.shape[0]},) to match {frames.shape[0]} "
            f"frames, got shape {frame_t_us.shape}"
        )
    if frame_t_us.size > 1 and np.any(np.diff(frame_t_us) < 0):
        raise ValueError("frame_t_us must be sorted in non-decreasing order")
    return frames, frame_t_us


def _spike_bins(t_s: np.ndarray, start_bins: np.ndarray, window_s: float, dt_us: float, n_bins: int):
    """The bin of every pixel's spike in every frame at once (computed in place of ``t_s``), and
    which fall on the grid; NaN (no spike) propagates and fails the range test."""
    last_bin = np.ceil(start_bins + window_s * 1e6 / dt_us - _EPS_BINS) - 1
    with np.errstate(invalid="ignore"):
        b = t_s
        b *= 1e6 / dt_us
        b += start_bins
        b += _EPS_BINS
        np.floor(b, out=b)
        np.minimum(b, last_bin, out=b)  # a spike at exactly T_s stays in its own window
        in_grid = (b >= 0) & (b < n_bins)
    return b, in_grid


def _polarity_hits(cur: np.ndarray, prev: np.ndarray, in_grid: np.ndarray, min_change_mm: float):
    """[OFF, ON] spikes: where depth shrank or grew by at least ``min_change_mm`` since the frame
    before; pixels without a return in either frame stay silent."""
    diff = cur - prev
    both = in_grid & (prev > 0)  # in_grid implies the current pixel is valid
    on = both & (diff > 0) & (diff >= min_change_mm)  # depth increased: ON, channel 1
    off = both & (diff < 0) & (-diff >= min_change_mm)  # depth decreased: OFF, channel 0
    return [(0, np.flatnonzero(off)), (1, np.flatnonzero(on))]


# --------------------------------------------------------------------------------------------
# The whole gesture in the window, whatever its length (the person crop is a data step:
# snnstudy.data.resize.person_box, data.person_crop).
# --------------------------------------------------------------------------------------------


#: ``encoding.sample_ms`` beyond this many times the longest recording is refused: nearly all of
#: every input would be padding (memory and time for nothing).
WINDOW_FACTOR = 4.0


def check_window(sample_ms: float, durations_ms: Sequence[float], input_bytes: int) -> str | None:
    """Refuse a window far longer than every recording, and return a warning for one that is
    longer than all of them (what the padding costs), else None."""
    longest = max(durations_ms, default=0.0)
    if longest <= 0 or sample_ms <= longest:
        return None
    pad = 1.0 - longest / sample_ms
    cost = f"{100 * pad:.0f}% of every input is padding ({input_bytes / 2**20:.1f} MiB of spikes per sample)"
    if sample_ms > WINDOW_FACTOR * longest:
        raise ConfigError("encoding.sample_ms", sample_ms, f"{sample_ms / longest:.0f}x the longest recording "
                          f"({longest:.0f} ms): {cost}; at most {WINDOW_FACTOR:g}x ({WINDOW_FACTOR * longest:.0f} ms) "
                          f"is allowed, and {longest:.0f} ms covers every recording")
    return f"encoding.sample_ms={sample_ms:g} is longer than every recording (the longest is {longest:.0f} ms): {cost}"


def resample_frames(n_frames: int, sample_ms: float, fps: float) -> np.ndarray:
    """Indices of the frames that resample a recording of ``n_frames`` to the window at its own
    frame rate: ``sample_ms * fps`` frames evenly over the whole recording (frames repeated for a
    short one, skipped for a long one), so every gesture fills the window at the same density."""
    n_out = max(1, int(round(_check_positive("sample_ms", sample_ms) * _check_positive("fps", fps) / 1e3)))
    return np.minimum((np.arange(n_out) * max(int(n_frames), 1)) // n_out, max(int(n_frames) - 1, 0))


def fit_frame_times(n_frames: int, sample_ms: float) -> tuple[np.ndarray, float]:
    """Frame start times (us) that spread ``n_frames`` evenly over ``sample_ms``, and the time
    each frame then owns (ms). UTD-MHAD gestures last 1.4-4.2 s: a window from the start cuts
    the long ones and leaves the short ones silent at the end; fitted, every one fills it."""
    step_ms = _check_positive("sample_ms", sample_ms) / max(int(n_frames), 1)
    return np.floor(np.arange(int(n_frames)) * step_ms * 1e3).astype(np.int64), step_ms
