"""Spike encodings for both sensors (paper section "SIGNAL ENCODING").

Event streams already are spikes and only need binning onto the simulation grid; depth frames
are turned into spikes by time-to-first-spike (TTFS) coding inside each frame's time window.
Every encoder returns float32 arrays laid out (C, H, W, T), time last, without a batch axis,
so the model can stack samples itself. Polarity channels are always ordered [OFF, ON] so that
event and depth inputs line up channel for channel in the fusion network.
"""

from __future__ import annotations

from snnstudy.data.resize import downsample_depth
from snnstudy.data.types import EVENT_DTYPE

from .augment import Augment, augment_spikes
from .depth import (
    WINDOW_FACTOR,
    check_window,
    depth_to_spikes,
    depth_ttfs_times,
    fit_frame_times,
    resample_frames,
)
from .encoders import (
    ENCODERS,
    DepthEncoder,
    DepthTTFSConfig,
    Encoder,
    EventBinnedConfig,
    EventEncoder,
    encoder_options,
    make_encoder,
)
from .events import events_to_spikes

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
    "check_window",
    "WINDOW_FACTOR",
    "encoder_options",
    "EventBinnedConfig",
    "DepthTTFSConfig",
]
