"""Containers shared by every data source: one recording of one gesture."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Field names as tonic uses them; t in microseconds, p in {0 (OFF), 1 (ON)}.
EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "u1")])


@dataclass
class Recording:
    """One labelled gesture from a synchronized event + depth rig.

    Either modality may be missing (``None``) for single-sensor datasets.
    ``depth`` is (F, H, W) uint16 millimetres, 0 = no return; ``depth_t_us`` holds the
    start time of each frame on the same clock as the events.
    """

    label: int
    subject: int
    trial: int
    duration_us: int
    events: np.ndarray | None = None
    event_size: tuple[int, int] | None = None  # (width, height)
    depth: np.ndarray | None = None
    depth_t_us: np.ndarray | None = None
    fps: float | None = None
