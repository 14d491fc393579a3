# The paper's datasets, one per arm, under one root (data=paper, set by +experiment=paper):
# the event arm pretrains on DVS-Gesture + the bags' events, the depth arm on UTD-MHAD +
# UTD Kinect-V2 + the bags' depth, and fusion trains on the bags (both sensors). Every source
# keeps its own split protocol; all share the gesture vocabulary chosen below.
name: per_arm
label: paper
root: ${oc.env:SNNSTUDY_DATA_ROOT,null}   # one folder holding the four downloads (layout below)
vocabulary: core             # core | extended (snnstudy/data/vocabulary/sets.yaml)
on_error: skip               # skip unreadable files (listed in each run) | fail
layout:                      # folder under root: what to download into it
  DvsGesture: "IBM DVS128 Gesture (https://research.ibm.com/interactive/dvsgesture/), DvsGesture.tar.gz unpacked: user*_*.aedat + _labels.csv"
  UTD-MHAD: "UTD-MHAD depth (https://www.utdallas.edu/~kehtar/UTD-MHAD.html), Depth.zip unpacked: a*_s*_t*_depth.mat"
  UTD-Kinect2: "UTD Kinect-V2 action dataset (http://www.utdallas.edu/~kehtar/Kinect2Dataset.zip, readme Kinect2DatasetReadme.pdf beside it), the depth .mat files"
  bags: "the event (ATIS) + depth (RealSense) ROS bags, each with <bag>_labels.csv (the authors' own recordings, on request)"
needs:                       # which folders each arm reads
  event: [DvsGesture, bags]
  depth: [UTD-MHAD, UTD-Kinect2, bags]
  fusion: [bags]
event:
  name: multi
  vocabulary: ${..vocabulary}
  on_error: ${..on_error}
  sources:
    - {name: dvs_gesture, root: "${data.root}/DvsGesture"}
    - {name: rosbag, root: "${data.root}/bags", modalities: [event]}
depth:
  name: multi
  vocabulary: ${..vocabulary}
  on_error: ${..on_error}
  sources:
    - {name: utd_mhad, root: "${data.root}/UTD-MHAD"}
    - {name: utd_kinect2, root: "${data.root}/UTD-Kinect2"}
    - {name: rosbag, root: "${data.root}/bags", modalities: [depth]}
fusion:
  name: rosbag
  root: "${data.root}/bags"
  vocabulary: ${..vocabulary}
  on_error: ${..on_error}
