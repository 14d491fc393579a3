"""Crop, resize and clip of decoded recordings, before they are cached.

Depth is area-resized over valid pixels only: plain averaging would mix "no return" zeros into
real depths and invent near objects at edges. The encoder uses the same rule to fit any source
to the network input, so resizing here first only makes the cache smaller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from snnstudy.errors import ConfigError


def _size(name: str, size) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (width, height) pair, got {size!r}") from None
    if width <= 0 or height <= 0:
        raise ValueError(f"{name} must be positive (width, height), got {size!r}")
    return width, height


def _block_sum(a: np.ndarray, axis: int, n_out: int, dtype=np.float32) -> np.ndarray:
    """Sum input cells that map to the same output cell, ``o = floor(i * n_out / n_in)``.

    The mapping repeats every ``n_in / gcd`` inputs, so for usual ratios (2, 2.5, ...) the sum
    is a handful of strided-slice additions, far faster than ``reduceat`` on small blocks, and
    it accumulates straight from the input dtype (no full-size float copy). Awkward ratios with
    long periods fall back to ``reduceat``; upsampling replicates (nearest neighbour).
    """
    n_in = a.shape[axis]
    if n_out == n_in:
        return a.astype(dtype, copy=False)
    if n_out > n_in:
        return np.take(a, np.arange(n_out) * n_in // n_out, axis=axis).astype(dtype, copy=False)
    owner = np.arange(n_in) * n_out // n_in
    g = math.gcd(n_in, n_out)
    p_in, p_out = n_in // g, n_out // g
    if p_in > 8:
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        return np.add.reduceat(a, starts, axis=axis, dtype=dtype)
    shape = list(a.shape)
    shape[axis] = n_out
    out = np.zeros(shape, dtype=dtype)
    lead = (slice(None),) * axis
    for j in range(p_in):  # loop over the offsets within one period, not over pixels
        dst = out[lead + (slice(int(owner[j]), None, p_out),)]
        np.add(dst, a[lead + (slice(j, None, p_in),)], out=dst, casting="unsafe")
    return out


def downsample_depth(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Area-resize (F, H, W) depth to (F, H', W') averaging only valid (non-zero) pixels.

    A block without any valid pixel stays 0 (no return). Returns float32 (ample for
    millimetres, and half the memory traffic of float64 in the encoder).
    """
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must have shape (F, H, W), got shape {frames.shape}")
    out_w, out_h = _size("size", size)
    if frames.shape[1:] == (out_h, out_w):
        return frames.astype(np.float32)
    valid = frames > 0
    if not np.issubdtype(frames.dtype, np.unsignedinteger):
        frames = np.where(valid, frames, 0)  # keeps negative / NaN junk out of the block sums
    # Integer accumulators are exact and faster than casting into float adds; uint32 holds
    # sums of up to 65536 uint16 pixels per block. Width first: it shrinks the array early.
    small_int = np.issubdtype(frames.dtype, np.integer) and frames.dtype.itemsize <= 2
    acc = np.uint32 if small_int else np.float64
    total = _block_sum(_block_sum(frames, 2, out_w, acc), 1, out_h, acc)
    valid = valid.view(np.uint8)
    count = _block_sum(_block_sum(valid, 2, out_w, np.uint32), 1, out_h, np.uint32)
    mean = total.astype(np.float32)
    return np.divide(mean, count, out=np.zeros_like(mean), where=count > 0)


# ------------------------------------------------------------------------------------------
# Per-source preprocessing (data.crop, data.resize, data.clip_ms)
# ------------------------------------------------------------------------------------------


def resize_for(resize, modality: str) -> tuple[int, int] | None:
    """``data.resize``: [width, height] for every modality, or {event: [w, h], depth: [w, h]}."""
    r = resize.get(modality) if isinstance(resize, Mapping) else resize
    if r is None:
        return None
    try:
        w, h = (int(v) for v in r)
    except (TypeError, ValueError):
        w = h = 0
    if w < 1 or h < 1:
        raise ConfigError("data.resize", resize, "give [width, height] or {event: [w, h], depth: [w, h]}")
    return w, h


def _target(size, resize) -> tuple[int, int]:
    """Scale down only: each axis to min(current, asked). An upscaled cache would only be bigger;
    the encoder fits every source to the network input anyway."""
    return min(int(size[0]), resize[0]), min(int(size[1]), resize[1])


def crop_events(ev: np.ndarray, size, crop):
    if not crop:
        return ev, size
    x0, y0, w, h = (int(v) for v in crop)
    keep = (ev["x"] >= x0) & (ev["x"] < x0 + w) & (ev["y"] >= y0) & (ev["y"] < y0 + h)
    ev = ev[keep].copy()
    ev["x"] -= x0
    ev["y"] -= y0
    return ev, (w, h)


def crop_depth(depth: np.ndarray, crop):
    if not crop:
        return depth
    x0, y0, w, h = (int(v) for v in crop)
    return np.ascontiguousarray(depth[:, y0 : y0 + h, x0 : x0 + w])


def person_box(depth: np.ndarray, aspect: float, margin: float = 0.1,
               min_frac: float = 0.02) -> tuple[int, int, int, int]:
    """(x0, y0, width, height) of the person over a recording (F, H, W), grown by ``margin`` of
    its size on each side and then to ``aspect`` (width / height), around its centre.

    The person is the pixels with a return in at least ``min_frac`` of the frames: UTD-MHAD's
    frames hold only the person (about 8% of the pixels), and the union over time includes
    where the arms reach, while single-frame speckle stays out. The box may reach past the
    frame (:func:`crop_box` pads it); no pixel seen: the whole frame.
    """
    depth = np.asarray(depth)
    n, h, w = depth.shape
    seen = (depth > 0).sum(axis=0) >= max(1.0, float(min_frac) * n)
    if not seen.any():
        return 0, 0, w, h
    ys, xs = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
    cx, cy = (xs[0] + xs[-1] + 1) / 2, (ys[0] + ys[-1] + 1) / 2
    bw, bh = (xs[-1] + 1 - xs[0]) * (1 + 2 * margin), (ys[-1] + 1 - ys[0]) * (1 + 2 * margin)
    bw, bh = max(bw, bh * aspect), max(bh, bw / aspect)
    bw, bh = max(1, int(round(bw))), max(1, int(round(bh)))
    return int(round(cx - bw / 2)), int(round(cy - bh / 2)), bw, bh


def crop_box(depth: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """``depth`` (F, H, W) cut to ``box`` (x0, y0, width, height); what lies outside the frame
    is 0 (no return)."""
    x0, y0, bw, bh = (int(v) for v in box)
    n, h, w = depth.shape
    out = np.zeros((n, bh, bw), dtype=depth.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + bw, w), min(y0 + bh, h)
    if sx1 > sx0 and sy1 > sy0:
        out[:, sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = depth[:, sy0:sy1, sx0:sx1]
    return out


def resize_events(ev: np.ndarray, size, resize):
    if resize is None or size is None:
        return ev, size
    w, h = _target(size, resize)
    if (w, h) == tuple(size):
        return ev, size
    ev = ev.copy()
    ev["x"] = ev["x"].astype(np.int64) * w // int(size[0])
    ev["y"] = ev["y"].astype(np.int64) * h // int(size[1])
    return ev, (w, h)


def resize_depth(depth: np.ndarray | None, resize):
    """Back to uint16 millimetres after the valid-pixel area average."""
    if resize is None or depth is None:
        return depth
    w, h = _target((depth.shape[2], depth.shape[1]), resize)
    if depth.shape[1:] == (h, w):
        return depth
    if len(depth) == 0:
        return np.zeros((0, h, w), np.uint16)
    return np.rint(downsample_depth(depth, (w, h))).astype(np.uint16)


def clip(ev, depth, depth_t, clip_ms):
    """Keep only the first ``clip_ms`` of a sample (``data.clip_ms``; null keeps all)."""
    if not clip_ms:
        return ev, depth, depth_t
    w = int(float(clip_ms) * 1000)
    if ev is not None:
        ev = ev[ev["t"] < w]
    if depth is not None:
        keep = depth_t < w
        depth, depth_t = depth[keep], depth_t[keep]
    return ev, depth, depth_t


def clipped_duration(duration_us: int, clip_ms) -> int:
    return int(duration_us) if not clip_ms else min(int(duration_us), int(float(clip_ms) * 1000))
