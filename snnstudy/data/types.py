"""Containers shared by every data source: a recording, a labelled sample before decoding, a split."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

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


@dataclass
class Sample:
    """One labelled sample before decoding: where it comes from and how to cut it."""

    path: Path
    label: str  # native class name
    subject: int
    trial: int
    split: str  # "train" | "test": the source's own protocol; validation is cut from "train"
    start_us: int | None = None
    end_us: int | None = None
    row: int = 0  # 1-based data row in the labels CSV (0: whole file)
    class_id: int = 0  # 1-based class number as the labels CSV has it


@dataclass
class Split:
    """A source's recordings by subject: train, validation (from the training part only) and test.

    ``val`` is empty when ``data.val_subjects=[]``. Recordings are ordered (subject, class, trial).
    """

    train: list[Recording]
    test: list[Recording]
    classes: list[str]
    modalities: tuple[str, ...]  # which sensors the recordings carry: "event", "depth"
    val: list[Recording] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # "path: reason" of files left out
