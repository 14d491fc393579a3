"""Event + depth ROS bags (ROS1 .bag, ROS2 folders / .db3 / .mcap), e.g. ATIS + RealSense.

Subjects come from the bag names (``data.subject_pattern``); there is no fixed protocol, so
``data.test_subjects`` and ``data.val_subjects`` default to none and are set per collection.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..faults import FAULTS
from ..readers import dvs_gesture
from ..readers.errors import DataFormatError
from ..readers.rosbag import read_bag
from ..resize import clip, clipped_duration, crop_depth, crop_events, resize_depth, resize_events, resize_for
from ..types import Recording, Sample
from . import ReleaseConfig, Source, choice, require_root

GESTURES = ["right_hand_wave", "left_hand_wave", "hand_clapping", "right_arm_clockwise",
            "right_arm_counter_clockwise", "swipe_left", "swipe_right", "push", "arm_cross", "throw"]


@dataclass
class RosbagConfig(ReleaseConfig):
    name: str = "rosbag"
    event_topic: str | None = None  # null = auto
    depth_topic: str | None = None
    modalities: list[str] = field(default_factory=lambda: ["event", "depth"])  # topics that must be present
    labels: str = "csv"  # csv: <bag>_labels.csv | per_bag: data.bag_labels or the parent folder
    bag_labels: dict[str, Any] = field(default_factory=dict)
    classes: list[str] = field(default_factory=lambda: list(GESTURES))
    subject_pattern: str = r"(?:user|subject|s)(\d+)"
    test_subjects: list[int] = field(default_factory=list)
    fps: float | None = None  # null = from the depth stamps

    def __post_init__(self):
        super().__post_init__()
        choice("labels", self.labels, ("csv", "per_bag"))
        for m in self.modalities:
            choice("modalities", m, ("event", "depth"))
        try:
            re.compile(self.subject_pattern)
        except re.error as exc:
            from snnstudy.errors import ConfigError

            raise ConfigError("data.subject_pattern", self.subject_pattern, f"not a regular expression: {exc}") from None


def bag_paths(root: Path) -> list[Path]:
    if root.is_file() or (root / "metadata.yaml").exists():
        return [root]
    found = sorted(set(root.rglob("*.bag")) | {p.parent for p in root.rglob("metadata.yaml")})
    lone = [p for p in root.rglob("*.db3") if not (p.parent / "metadata.yaml").exists()]
    lone += [p for p in root.rglob("*.mcap") if not (p.parent / "metadata.yaml").exists()]
    return sorted(found + lone)


def labels_csv(bag: Path) -> Path:
    stem = bag.name if bag.is_dir() else bag.stem
    return bag.parent / f"{stem}_labels.csv"


class Rosbag(Source):
    name = "rosbag"
    modalities = ("event", "depth")
    Config = RosbagConfig

    def index(self, skips):
        root = require_root(self.cfg, self.name)
        classes = list(self.cfg.classes)
        if not classes:
            raise ValueError("data.classes: the gesture names the bags' labels refer to are required")
        pattern = re.compile(self.cfg.subject_pattern)
        test = set(self.cfg.test_subjects)
        bags = bag_paths(root)
        if not bags:
            raise FileNotFoundError(f"{root}: no ROS bags (.bag, rosbag2 folders, .db3, .mcap) found")
        samples = []
        for k, bag in enumerate(bags):
            stem = bag.name if bag.is_dir() else bag.stem
            m = pattern.search(stem)
            subject = int(m[1]) if m else 0
            split = "test" if subject in test else "train"
            try:
                if self.cfg.labels == "csv":
                    csv = labels_csv(bag)
                    if not csv.exists():
                        raise DataFormatError(bag, f"labels file {csv.name} is missing (data.labels=csv)")
                    rows = dvs_gesture.read_labels(csv, len(classes))
                    samples += [Sample(bag, classes[c - 1], subject, k, split, int(s), int(e), r, int(c))
                                for r, (c, s, e) in enumerate(rows, start=1)]
                else:
                    name = self.cfg.bag_labels.get(stem) or bag.parent.name
                    if name not in classes:
                        raise DataFormatError(bag, f"no label: {stem!r} not in data.bag_labels and folder "
                                                   f"{bag.parent.name!r} is not a class")
                    samples.append(Sample(bag, name, subject, k, split))
            except FAULTS as exc:  # a labels CSV holding 1e30 or inf included
                skips.add(labels_csv(bag) if self.cfg.labels == "csv" else bag, exc)
        return samples, classes

    def decode(self, path: Path, samples: list[Sample]) -> list[Recording]:
        need = tuple(self.cfg.modalities)
        bag = read_bag(path, self.cfg.event_topic, self.cfg.depth_topic, need=need)
        fps = self.cfg.fps
        if bag.depth_t_us is not None and len(bag.depth_t_us) > 1 and not fps:
            fps = float(1e6 / np.median(np.diff(bag.depth_t_us)))
        last = bag.duration_us - 1
        crop, clip_ms = self.cfg.crop, self.cfg.clip_ms
        out = []
        for smp in samples:
            s, e = (smp.start_us, smp.end_us) if smp.start_us is not None else (0, bag.duration_us)
            if e <= 0 or s > last:
                raise DataFormatError(path, f"label row {smp.row} ({smp.class_id},{s},{e}) lies outside "
                                            f"the recording [0, {last}] us")
            ev = depth = dt = size = None
            # both streams are decoded (the clock's origin is the earlier of them), only the
            # configured modalities are kept
            if bag.events is not None and "event" in need:
                i, j = np.searchsorted(bag.events["t"], [s, e])
                ev = bag.events[i:j].copy()
                ev["t"] -= s
                ev, size = crop_events(ev, (bag.width, bag.height), crop)
                ev, size = resize_events(ev, size, resize_for(self.cfg.resize, "event"))
            if bag.depth is not None and "depth" in need:
                keep = (bag.depth_t_us >= s) & (bag.depth_t_us < e)
                depth = resize_depth(crop_depth(bag.depth[keep], crop), resize_for(self.cfg.resize, "depth"))
                dt = bag.depth_t_us[keep] - s
            ev, depth, dt = clip(ev, depth, dt, clip_ms)
            out.append(Recording(0, smp.subject, smp.trial, clipped_duration(e - s, clip_ms), events=ev,
                                 event_size=size, depth=depth, depth_t_us=dt, fps=fps))
        return out

    def present_modalities(self, recs):
        """The configured modalities that every recording carries."""
        mods = tuple(m for m in ("event", "depth") if m in self.cfg.modalities)
        return tuple(m for m in mods if all((r.events if m == "event" else r.depth) is not None for r in recs))
