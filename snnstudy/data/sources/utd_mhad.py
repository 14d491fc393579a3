"""UTD-MHAD depth (Kinect v1): ``aA_sS_tT_depth.mat``, cross-subject (odd subjects train)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from snnstudy.errors import ConfigError

from ..readers import utd
from ..readers.errors import DataFormatError
from ..resize import clip, crop_box, crop_depth, person_box, resize_depth, resize_for
from ..types import Recording, Sample
from . import ReleaseConfig, Source, require_root

log = logging.getLogger(__name__)

ACTIONS = ["swipe_left", "swipe_right", "wave", "clap", "throw", "arm_cross", "basketball_shoot", "draw_x",
           "draw_circle_cw", "draw_circle_ccw", "draw_triangle", "bowling", "boxing", "baseball_swing",
           "tennis_swing", "arm_curl", "tennis_serve", "push", "knock", "catch", "pickup_throw", "jog", "walk",
           "sit2stand", "stand2sit", "lunge", "squat"]


@dataclass
class UtdConfig(ReleaseConfig):
    name: str = "utd_mhad"
    variable: str | None = "d_depth"  # the MAT variable (null: whichever depth variable the file has)
    test_subjects: list[int] = field(default_factory=lambda: [2, 4, 6, 8])
    val_subjects: list[int] = field(default_factory=lambda: [7])
    fps: float = 30.0
    actions: list[str] = field(default_factory=lambda: list(ACTIONS))  # 1-based file order
    resize: Any = field(default_factory=lambda: [160, 120])  # the network's depth input
    # crop each recording to the box its person fills (person_box, grown by person_margin of
    # its size on each side, to resize's aspect ratio) before resizing and caching
    person_crop: bool = False
    person_margin: float = 0.1
    # validation subjects when val_subjects is [] and no test subject is under root (the release's
    # training half only): a run then still has something to score
    val_without_test: list[int] = field(default_factory=list)


class UtdMhad(Source):
    name = "utd_mhad"
    modalities = ("depth",)
    Config = UtdConfig
    suffix = "_depth.mat"

    def __init__(self, cfg, key: str = "data"):
        super().__init__(cfg, key)
        if not 0 <= float(cfg.person_margin) <= 1:
            raise ConfigError(f"{key}.person_margin", cfg.person_margin, "a fraction of the box in [0, 1]")

    def index(self, skips):
        root = require_root(self.cfg, self.name)
        actions = list(self.cfg.actions)
        if not actions:
            raise ValueError("data.actions: the action names of the release (1-based order) are required")
        test = set(self.cfg.test_subjects)
        samples = []
        for p in sorted(root.rglob(f"*{self.suffix}")):
            try:
                a, s, t = utd.parse_name(p)
                if not 1 <= a <= len(actions):
                    raise DataFormatError(p, f"action a{a} outside 1..{len(actions)} (data.actions)")
            except DataFormatError as exc:
                skips.add(p, exc)
                continue
            samples.append(Sample(p, actions[a - 1], s, t, "test" if s in test else "train"))
        if not samples:
            raise FileNotFoundError(f"{root}: no aA_sS_tT{self.suffix} files found")
        if not self.cfg.val_subjects and self.cfg.val_without_test and not any(s.split == "test" for s in samples):
            self.cfg.val_subjects = list(self.cfg.val_without_test)
            log.info("data.val_without_test: no test subject under data.root, so subject(s) %s validate",
                     self.cfg.val_subjects)
        return samples, actions

    def decode(self, path: Path, samples: list[Sample]) -> list[Recording]:
        depth = crop_depth(utd.read_depth_mat(path, self.cfg.variable), self.cfg.crop)
        size = resize_for(self.cfg.resize, "depth")
        if self.cfg.person_crop:
            aspect = size[0] / size[1] if size else depth.shape[2] / depth.shape[1]
            depth = crop_box(depth, person_box(depth, aspect, float(self.cfg.person_margin)))
        depth = resize_depth(depth, size)
        fps = float(self.cfg.fps)
        t = np.round(np.arange(len(depth)) * 1e6 / fps).astype(np.int64)
        _, depth, t = clip(None, depth, t, self.cfg.clip_ms)
        smp = samples[0]
        return [Recording(0, smp.subject, smp.trial, int(round(len(depth) * 1e6 / fps)), depth=depth,
                          depth_t_us=t, fps=fps)]
