"""Spike encodings for both sensors (paper section "SIGNAL ENCODING").

Event streams already are spikes and only need binning onto the simulation grid; depth frames
are turned into spikes by time-to-first-spike (TTFS) coding inside each frame's time window.
Every encoder returns float32 arrays laid out (C, H, W, T), time last, without a batch axis,
so the model can stack samples itself. Polarity channels are always ordered [OFF, ON] so that
event and depth inputs line up channel for channel in the fusion network.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from snnstudy.data.resize import downsample_depth
from snnstudy.data.types import EVENT_DTYPE
from snnstudy.errors import ConfigError
from snnstudy.registry import PluginConfig, Registry
from snnstudy.schema import Accumulate, DMax, Number, Ordering, Polarity, Timing, Transform

__all__ = [
    "EVENT_DTYPE",
    "events_to_spikes",
    "depth_to_spikes",
    "depth_ttfs_times",
    "downsample_depth",
    "ENCODERS",
    "Encoder",
    "make_encoder",
    "EventEncoder",
    "DepthEncoder",
    "Augment",
    "augment_spikes",
    "fit_frame_times",
    "resample_frames",
]

# Tolerance (in bins) when flooring float times, so that a time that is mathematically on a bin
# edge (e.g. (1 - 1600/4000) / 30 s = 20 ms, computed as 19.999999999999996 ms) is not pushed
# into the previous bin by rounding error.
_EPS_BINS = 1e-9

# The choices are the config schema's (snnstudy.schema), so both always agree.
_ACCUMULATE = tuple(Accumulate)
_TRANSFORMS = tuple(Transform)
_ORDERINGS = tuple(Ordering)
_D_MAX_MODES = tuple(DMax)
_POLARITIES = tuple(Polarity)

# Errors name the argument, or the config key when an encoder is built from the config; they
# are ConfigErrors (ValueErrors) so the command line prints them as one line.


def _check_choice(name: str, value, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(name, str(value), f"must be one of {[str(a) for a in allowed]}")


def _check_positive(name: str, value) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(name, value, "must be a positive finite number")
    return value


def _check_grid(dt_ms, sample_ms, prefix: str = "") -> int:
    """Validate the time grid once for both encoders; returns the number of bins T."""
    dt_ms = _check_positive(prefix + "dt_ms", dt_ms)
    sample_ms = float(sample_ms)
    if not np.isfinite(sample_ms) or sample_ms < dt_ms:
        raise ConfigError(prefix + "sample_ms", sample_ms, f"must be finite and at least dt_ms ({dt_ms!r})")
    return int(round(sample_ms / dt_ms))


def _check_size(name: str, size) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ConfigError(name, size, "must be a (width, height) pair") from None
    if width <= 0 or height <= 0:
        raise ConfigError(name, list(size), "must be positive (width, height)")
    return width, height


# --------------------------------------------------------------------------------------------
# Events
# --------------------------------------------------------------------------------------------


def events_to_spikes(
    events: np.ndarray,
    sensor_size: tuple[int, int],
    size: tuple[int, int],
    dt_ms: float,
    sample_ms: float,
    t0_us: int = 0,
    accumulate: str = "binary",
) -> np.ndarray:
    """Bin an event stream into a (2, H', W', T) spike tensor.

    Channel 0 holds OFF events (p == 0), channel 1 ON events (p > 0). ``sensor_size`` and
    ``size`` are (width, height). Coordinates are scaled as ``x * W' // W`` so any ratio works;
    "binary" keeps at most one spike per cell (SNN inputs are spikes), "count" keeps counts.
    Only events with ``t0_us <= t < t0_us + sample_ms * 1000`` are used.
    """
    _check_choice("accumulate", accumulate, _ACCUMULATE)
    n_bins = _check_grid(dt_ms, sample_ms)
    sensor_w, sensor_h = _check_size("sensor_size", sensor_size)
    out_w, out_h = _check_size("size", size)
    names = getattr(getattr(events, "dtype", None), "names", None)
    if names is None or not {"x", "y", "t", "p"} <= set(names):
        raise ValueError(
            f"events must be a structured array with fields x, y, t, p (EVENT_DTYPE), "
            f"got dtype {getattr(events, 'dtype', type(events))}"
        )
    events = events.reshape(-1)
    n_cells = 2 * out_h * out_w * n_bins
    if events.size == 0:
        return np.zeros((2, out_h, out_w, n_bins), dtype=np.float32)

    x = events["x"].astype(np.int64)
    y = events["y"].astype(np.int64)
    x_min, x_max, y_min, y_max = x.min(), x.max(), y.min(), y.max()
    if x_min < 0 or y_min < 0 or x_max >= sensor_w or y_max >= sensor_h:
        raise ValueError(
            f"event coordinates outside the sensor: x in [{x_min}, {x_max}], "
            f"y in [{y_min}, {y_max}] (max x={x_max}, max y={y_max}), but "
            f"sensor_size (width, height) = ({sensor_w}, {sensor_h})"
        )

    t_rel = events["t"].astype(np.int64) - int(t0_us)
    keep = (t_rel >= 0) & (t_rel < float(sample_ms) * 1000.0)
    t_bin = np.floor(t_rel[keep] / (float(dt_ms) * 1000.0) + _EPS_BINS).astype(np.int64)
    in_grid = t_bin < n_bins  # round(sample/dt) may give fewer bins than the window covers
    t_bin = t_bin[in_grid]
    xs = x[keep][in_grid] * out_w // sensor_w
    ys = y[keep][in_grid] * out_h // sensor_h
    ch = (events["p"][keep][in_grid] > 0).astype(np.int64)

    flat = ((ch * out_h + ys) * out_w + xs) * n_bins + t_bin
    if accumulate == "binary":
        out = np.zeros(n_cells, dtype=np.float32)
        out[flat] = 1.0
    else:
        out = np.bincount(flat, minlength=n_cells).astype(np.float32)
    return out.reshape(2, out_h, out_w, n_bins)


# --------------------------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------------------------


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
    _check_choice("transform", transform, _TRANSFORMS)
    _check_choice("ordering", ordering, _ORDERINGS)
    _check_choice("d_max", d_max, _D_MAX_MODES)
    _check_choice("polarity", polarity, _POLARITIES)
    n_bins = _check_grid(dt_ms, sample_ms)
    fps = _check_positive("fps", fps)
    out_w, out_h = _check_size("size", size)
    window_s = 1.0 / fps if window_ms is None else _check_positive("window_ms", window_ms) / 1e3
    if d_max == "fixed":
        d_max_mm = _check_positive("d_max_mm", d_max_mm)
    min_change_mm = float(min_change_mm)
    if not np.isfinite(min_change_mm) or min_change_mm < 0:
        raise ValueError(f"min_change_mm must be >= 0, got {min_change_mm!r}")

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

    # Spike bin for every pixel of every frame at once; NaN (no spike) propagates and is
    # rejected by the range test below.
    start_bins = rel_us[lo:hi].reshape(1, 1, n_frames) / dt_us
    last_bin = np.ceil(start_bins + window_s * 1e6 / dt_us - _EPS_BINS) - 1
    with np.errstate(invalid="ignore"):
        b = t_s
        b *= 1e6 / dt_us
        b += start_bins
        b += _EPS_BINS
        np.floor(b, out=b)
        np.minimum(b, last_bin, out=b)  # a spike at exactly T_s stays in its own window
        in_grid = (b >= 0) & (b < n_bins)

    # Scatter through flat indices: flatnonzero + take is several times faster than boolean
    # indexing of the 3-D arrays, and there are no python loops over pixels.
    plane = out_h * out_w * n_bins
    b += (np.arange(out_h * out_w, dtype=np.float64) * n_bins).reshape(out_h, out_w, 1)
    pos = b.reshape(-1)
    if polarity == "none":
        hits = [(0, np.flatnonzero(in_grid))]
    else:
        if first == lo:  # frame 0 of the recording: no reference frame
            prev = np.concatenate([np.zeros_like(cur[:, :, :1]), cur[:, :, :-1]], axis=2)
        else:
            prev = depth[:, :, :-1]
        diff = cur - prev
        both = in_grid & (prev > 0)  # in_grid implies the current pixel is valid
        on = both & (diff > 0) & (diff >= min_change_mm)  # depth increased: ON, channel 1
        off = both & (diff < 0) & (-diff >= min_change_mm)  # depth decreased: OFF, channel 0
        hits = [(0, np.flatnonzero(off)), (1, np.flatnonzero(on))]
    out = np.zeros(n_ch * plane, dtype=np.float32)
    for ch, idx in hits:
        out[pos.take(idx).astype(np.int64) + ch * plane] = 1.0
    return out.reshape(n_ch, out_h, out_w, n_bins)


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


# --------------------------------------------------------------------------------------------
# Training-time augmentation, on the encoded spikes (so the deterministic encoding can be kept):
# small moves in space and time and holes. Never a mirror: it turns swipe_left into swipe_right.
# --------------------------------------------------------------------------------------------


def _take_or_zero(x: np.ndarray, idx: np.ndarray, axis: int) -> np.ndarray:
    """``x`` re-indexed along ``axis`` (nearest neighbour); indices outside it give 0."""
    n = x.shape[axis]
    out = np.take(x, np.clip(idx, 0, n - 1), axis=axis)
    inside = (idx >= 0) & (idx < n)
    if not inside.all():
        shape = [1] * x.ndim
        shape[axis] = len(idx)
        out *= inside.reshape(shape).astype(out.dtype)
    return out


def _resample_index(n: int, factor: float, shift: float) -> np.ndarray:
    """Source index of every output cell when the axis is scaled by ``factor`` about its centre
    and moved by ``shift`` cells."""
    centre = (n - 1) / 2
    return np.floor((np.arange(n) - centre - shift) / factor + centre + 0.5).astype(np.int64)


def augment_spikes(x: np.ndarray, rng: np.random.Generator, shift: float = 0.0, scale: float = 0.0,
                   stretch: float = 0.0, offset: float = 0.0, drop: float = 0.0) -> np.ndarray:
    """A random variant of a spike tensor (C, H, W, T): moved by up to ``shift`` of its height and
    width, zoomed by up to ``scale``, played up to ``stretch`` slower or faster and ``offset`` of
    the window earlier or later, and each spike dropped with probability ``drop``. All 0: ``x``."""
    _, h, w, t = x.shape
    if shift or scale:
        factor = 1.0 + rng.uniform(-scale, scale)
        dy, dx = rng.uniform(-shift, shift, 2) * (h, w)
        x = _take_or_zero(x, _resample_index(h, factor, dy), 1)
        x = _take_or_zero(x, _resample_index(w, factor, dx), 2)
    if stretch or offset:
        factor = 1.0 + rng.uniform(-stretch, stretch)
        x = _take_or_zero(x, _resample_index(t, factor, rng.uniform(-offset, offset) * t), 3)
    if drop:
        x = x * (rng.random(x.shape, dtype=np.float32) >= drop).astype(x.dtype)
    return x


class Augment:
    """``encoding.augment`` bound to :func:`augment_spikes`; ``None`` from :meth:`from_config`
    when every amount is 0."""

    KEYS = ("shift", "scale", "stretch", "offset", "drop")

    def __init__(self, **amounts):
        self.amounts = {k: float(amounts.get(k, 0.0)) for k in self.KEYS}

    @classmethod
    def from_config(cls, encoding) -> Augment | None:
        aug = encoding.get("augment") or {}
        made = cls(**{k: aug[k] for k in cls.KEYS if k in aug})
        return made if any(made.amounts.values()) else None

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return augment_spikes(x, rng, **self.amounts)


# --------------------------------------------------------------------------------------------
# Encoders: an ``encoding`` config bound to the pure functions, applied to a Recording. Each
# modality's encoders are registered by name (encoding.<modality>.name); an encoder is built by
# ``from_config(encoding)`` from the shared time base and its own part of the config.
# --------------------------------------------------------------------------------------------

class Encoder(Protocol):
    """What an arm asks of an encoder: ``size``, the (width, height) it gives the network (the
    topology is checked against it before any data loads), and spikes (C, H, W, T) for a
    recording. Registered classes are built by ``from_config(encoding)``."""

    size: tuple[int, int]
    #: Same recording, same spikes: the arm may keep them instead of encoding every epoch.
    deterministic: bool

    def __call__(self, rec) -> np.ndarray: ...


ENCODERS: dict[str, Registry] = {
    "event": Registry("event encoder", "encoding.event.name"),
    "depth": Registry("depth encoder", "encoding.depth.name"),
}


def make_encoder(encoding, modality: str) -> Encoder:
    """The encoder that ``encoding.<modality>.name`` names, built (and so checked) from the config."""
    cls, _ = encoder_options(encoding, modality)  # the config's checks, before the encoder's own
    return cls.from_config(encoding)


def encoder_options(encoding, modality: str):
    """The encoder class ``encoding.<modality>.name`` names (``.module`` imported first) and its
    part of the config, typed and range-checked by the encoder's config dataclass."""
    return ENCODERS[modality].options(encoding[modality], f"encoding.{modality}")


@dataclass
class EventBinnedConfig(PluginConfig):
    """``encoding.event`` of the binned encoder (its Hydra schema too)."""

    size: list[int] = "???"  # type: ignore[assignment]  # (width, height) the network sees
    accumulate: Accumulate = "???"  # type: ignore[assignment]

    def __post_init__(self):
        _check_size("encoding.event.size", self.size)


@dataclass
class DepthTTFSConfig(PluginConfig):
    """``encoding.depth`` of the TTFS encoder (its Hydra schema too)."""

    size: list[int] = "???"  # type: ignore[assignment]
    transform: Transform = "???"  # type: ignore[assignment]
    ordering: Ordering = "???"  # type: ignore[assignment]
    d_max: DMax = "???"  # type: ignore[assignment]
    d_max_mm: Number = "???"  # type: ignore[assignment]
    polarity: Polarity = "???"  # type: ignore[assignment]
    min_change_mm: Number = "???"  # type: ignore[assignment]
    window_ms: Number | None = "???"  # type: ignore[assignment]
    timing: Timing = "???"  # type: ignore[assignment]

    def __post_init__(self):
        _check_size("encoding.depth.size", self.size)
        _check_positive("encoding.depth.d_max_mm", self.d_max_mm)
        if not (np.isfinite(self.min_change_mm) and self.min_change_mm >= 0):
            raise ConfigError("encoding.depth.min_change_mm", self.min_change_mm, "must be a finite number >= 0")
        if self.window_ms is not None:
            _check_positive("encoding.depth.window_ms", self.window_ms)


@ENCODERS["event"].register("binned", config=EventBinnedConfig)
class EventEncoder:
    """Recording -> event spike tensor (2, H, W, T): events binned onto the time grid."""

    deterministic = True

    def __init__(self, size, dt_ms, sample_ms, accumulate="binary"):
        self.size = _check_size("encoding.event.size", size)
        self.dt_ms, self.sample_ms, self.accumulate = float(dt_ms), float(sample_ms), str(accumulate)
        _check_grid(self.dt_ms, self.sample_ms, "encoding.")
        _check_choice("encoding.event.accumulate", self.accumulate, _ACCUMULATE)

    @classmethod
    def from_config(cls, enc) -> EventEncoder:
        ev = enc["event"]
        return cls(ev["size"], enc["dt_ms"], enc["sample_ms"], ev.get("accumulate", "binary"))

    def __call__(self, rec) -> np.ndarray:
        if rec.events is None:
            raise ValueError(f"recording (subject {rec.subject}, trial {rec.trial}) has no events")
        return events_to_spikes(rec.events, rec.event_size, self.size, self.dt_ms, self.sample_ms,
                                accumulate=self.accumulate)


@ENCODERS["depth"].register("ttfs", config=DepthTTFSConfig)
class DepthEncoder:
    """Recording -> depth TTFS spike tensor (C, H, W, T), from the ``encoding`` config."""

    KEYS = ("transform", "ordering", "d_max", "d_max_mm", "polarity", "min_change_mm", "window_ms")
    FRAMING = ("timing",)  # where the frames sit in the window
    CHOICES = {"transform": _TRANSFORMS, "ordering": _ORDERINGS, "d_max": _D_MAX_MODES, "polarity": _POLARITIES}
    deterministic = True

    def __init__(self, size, dt_ms, sample_ms, timing="start", **options):
        self.size = _check_size("encoding.depth.size", size)
        self.dt_ms, self.sample_ms = float(dt_ms), float(sample_ms)
        _check_grid(self.dt_ms, self.sample_ms, "encoding.")
        self.timing = str(timing)
        _check_choice("encoding.depth.timing", self.timing, tuple(Timing))
        unknown = sorted(set(options) - set(self.KEYS))
        if unknown:
            raise ConfigError(f"encoding.depth.{unknown[0]}", options[unknown[0]], f"not a TTFS option; have {list(self.KEYS)}")
        for key, allowed in self.CHOICES.items():
            if key in options:
                options[key] = str(options[key])
                _check_choice(f"encoding.depth.{key}", options[key], allowed)
        if "d_max_mm" in options:
            options["d_max_mm"] = _check_positive("encoding.depth.d_max_mm", options["d_max_mm"])
        if "min_change_mm" in options:
            change = float(options["min_change_mm"])
            if not np.isfinite(change) or change < 0:
                raise ConfigError("encoding.depth.min_change_mm", change, "must be a finite number >= 0")
            options["min_change_mm"] = change
        if options.get("window_ms") is not None:
            options["window_ms"] = _check_positive("encoding.depth.window_ms", options["window_ms"])
        self.options = options

    @classmethod
    def from_config(cls, enc) -> DepthEncoder:
        dp = enc["depth"]
        return cls(dp["size"], enc["dt_ms"], enc["sample_ms"], **{k: dp[k] for k in cls.KEYS + cls.FRAMING if k in dp})

    def __call__(self, rec) -> np.ndarray:
        if rec.depth is None:
            raise ValueError(f"recording (subject {rec.subject}, trial {rec.trial}) has no depth frames")
        depth, t_us, options = rec.depth, rec.depth_t_us, dict(self.options)
        if self.timing == "resample":
            depth = depth[resample_frames(len(depth), self.sample_ms, rec.fps)]
            t_us = np.round(np.arange(len(depth)) * 1e6 / rec.fps).astype(np.int64)
        elif self.timing == "fit":
            t_us, step_ms = fit_frame_times(len(depth), self.sample_ms)
            if options.get("window_ms") is None:
                options["window_ms"] = step_ms
        return depth_to_spikes(depth, t_us, rec.fps, self.size, self.dt_ms, self.sample_ms, **options)
