"""UTD Kinect-V2 action dataset (Chen 2016): ``aA_sS_tT_depth_K2.mat``, (424, 512, F) uint16 mm."""

from __future__ import annotations

from dataclasses import dataclass, field

from .utd_mhad import UtdConfig, UtdMhad

# Only a1 and a10 are verified; a2-a9 are placeholders (conf/data/utd_kinect2.yaml says so).
ACTIONS = ["right_hand_high_wave", "action_2", "action_3", "action_4", "action_5", "action_6", "action_7",
           "action_8", "action_9", "hand_clap"]


@dataclass
class Kinect2Config(UtdConfig):
    name: str = "utd_kinect2"
    variable: str | None = "depth_K2"
    test_subjects: list[int] = field(default_factory=lambda: [2, 4, 6])
    val_subjects: list[int] = field(default_factory=lambda: [5])
    actions: list[str] = field(default_factory=lambda: list(ACTIONS))


class UtdKinect2(UtdMhad):
    name = "utd_kinect2"
    Config = Kinect2Config
    suffix = "_depth_K2.mat"
