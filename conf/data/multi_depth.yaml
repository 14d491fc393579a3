# Depth arm pretraining: UTD-MHAD + UTD Kinect-V2 + the bags on a shared vocabulary.
# Each entry is merged over conf/data/<name>.yaml (roots from there or data.sources.N.root=...).
name: multi
vocabulary: core
on_error: skip
sources:
  - {name: utd_mhad}
  - {name: utd_kinect2}
  - {name: rosbag, modalities: [depth]}
