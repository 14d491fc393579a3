# IBM DVS128 Gesture (events only): point root at the unpacked DvsGesture/ release.
name: dvs_gesture
root: ${oc.env:SNNSTUDY_DVS_GESTURE_ROOT,null}   # the unpacked DvsGesture/ release (or set the env var)
# Official split: trials_to_train/test.txt if present, else users 01-23 train, 24-29 test.
val_subjects: [21, 22, 23]  # validation users, taken from the training list ([] = no validation)
classes: null               # null = the 11 release classes (1-based CSV order)
sensor_size: [128, 128]     # (width, height); coordinates are checked against it
honour_valid: false         # the release leaves the AEDAT valid bit 0
clip_ms: null               # keep only the first clip_ms of each sample (null = all)
window_ms: null             # deprecated name of clip_ms (accepted with a warning for one release)
crop: null                  # [x0, y0, width, height] before the encoder's resize
resize: null                # [width, height]: scale down to this (e.g. the network input) before caching
vocabulary: null            # null = own classes | core | extended (snnstudy/data/vocabulary)
on_error: skip              # skip (and list in the run record) | fail
cache: true                 # HDF5 cache of decoded samples under cache_dir/decoded
