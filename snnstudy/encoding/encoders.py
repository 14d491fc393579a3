"""Encoders: an ``encoding`` config bound to the pure functions, applied to a Recording. Each
modality's encoders are registered by name (``encoding.<modality>.name``), each with its typed
config; an encoder is built by ``from_config(encoding)`` from the shared time base and its own
part of the config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from snnstudy.errors import ConfigError
from snnstudy.registry import PluginConfig, Registry
from snnstudy.schema import Accumulate, DMax, Number, Ordering, Polarity, Timing, Transform

from .checks import (
    _ACCUMULATE,
    _D_MAX_MODES,
    _ORDERINGS,
    _POLARITIES,
    _TRANSFORMS,
    _check_choice,
    _check_grid,
    _check_positive,
    _check_size,
)
from .depth import depth_to_spikes, fit_frame_times, resample_frames
from .events import events_to_spikes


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
