"""IBM DVS128 Gesture: ``userNN_<light>.aedat`` + ``_labels.csv``, the official user split."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..faults import FAULTS
from ..readers import dvs_gesture
from ..readers.aedat import read_aedat
from ..readers.errors import DataFormatError
from ..resize import clip, clipped_duration, crop_events, resize_events, resize_for
from ..types import Recording, Sample
from . import ReleaseConfig, Source, require_root


@dataclass
class DvsGestureConfig(ReleaseConfig):
    name: str = "dvs_gesture"
    val_subjects: list[int] = field(default_factory=lambda: [21, 22, 23])  # users from the training list
    classes: list[str] | None = None  # null = the 11 release classes (1-based CSV order)
    sensor_size: list[int] = field(default_factory=lambda: list(dvs_gesture.SENSOR_SIZE))
    honour_valid: bool = False


class DvsGesture(Source):
    name = "dvs_gesture"
    modalities = ("event",)
    Config = DvsGestureConfig

    def index(self, skips):
        root = require_root(self.cfg, self.name)
        trials = dvs_gesture.find_trials(root)
        if not trials:
            raise FileNotFoundError(f"{root}: no userNN_<light>.aedat files found")
        split = dvs_gesture.official_split(root, trials)
        which = {tr.path: name for name, trs in split.items() for tr in trs}
        classes = list(self.cfg.classes or dvs_gesture.CLASSES)
        lights = sorted({tr.light for tr in trials})
        samples = []
        for tr in trials:
            if tr.path not in which:
                continue
            try:
                if not tr.labels.exists():
                    raise DataFormatError(tr.path, f"labels file {tr.labels.name} is missing")
                rows = dvs_gesture.read_labels(tr.labels, len(classes))
            except FAULTS as exc:  # a labels CSV holding 1e30 or inf included
                skips.add(tr.labels, exc)
                continue
            for k, (c, s, e) in enumerate(rows, start=1):
                samples.append(Sample(tr.path, classes[c - 1], tr.user, lights.index(tr.light), which[tr.path],
                                      int(s), int(e), k, int(c)))
        return samples, classes

    def decode(self, path: Path, samples: list[Sample]) -> list[Recording]:
        size = tuple(self.cfg.sensor_size)
        ev, _ = read_aedat(path, sensor_size=size, honour_valid=self.cfg.honour_valid)
        rows = np.array([(s.class_id, s.start_us, s.end_us) for s in samples], np.int64)
        segs = dvs_gesture.slice_rows(ev, rows, path, row_numbers=[s.row for s in samples])
        del ev
        out = []
        for smp, (_, seg, s, e) in zip(samples, segs, strict=True):
            seg, csize = crop_events(seg, size, self.cfg.crop)
            seg, csize = resize_events(seg, csize, resize_for(self.cfg.resize, "event"))
            seg, _, _ = clip(seg, None, None, self.cfg.clip_ms)
            out.append(Recording(0, smp.subject, smp.trial, clipped_duration(e - s, self.cfg.clip_ms), events=seg,
                                 event_size=csize))
        return out
