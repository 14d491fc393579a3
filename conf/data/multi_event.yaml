# Event arm pretraining: DVS-Gesture + the bags on a shared vocabulary; each source keeps its
# own split protocol. Each entry is merged over conf/data/<name>.yaml.
name: multi
vocabulary: core            # core | extended (snnstudy/data/vocabulary/sets.yaml)
on_error: skip
val_subjects: null          # null: each source its own (conf/data/<name>.yaml); []: no validation
sources:
  - {name: dvs_gesture}
  - {name: rosbag, modalities: [event]}
