# Depth arm pretraining: UTD-MHAD + UTD Kinect-V2 + the bags on a shared vocabulary.
# Each entry is merged over conf/data/<name>.yaml (roots from there or data.sources.N.root=...).
name: multi
vocabulary: core
on_error: skip
val_subjects: null          # null: each source its own (conf/data/<name>.yaml); []: no validation
sources:
  - {name: utd_mhad}
  - {name: utd_kinect2}
  - {name: rosbag, modalities: [depth]}
