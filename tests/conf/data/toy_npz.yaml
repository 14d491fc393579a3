# A dataset added from outside the package (tests/test_plugin_source.py defines its Source):
# data.module names the module to import, data.name the Source it registers.
name: toy_npz
module: test_plugin_source
root: null                   # a folder of s<subject>_<class>_t<trial>.npy event arrays
classes: [left_to_right, right_to_left]
sensor_size: [32, 32]
test_subjects: [2]
val_subjects: [1]
clip_ms: null
crop: null
resize: null
vocabulary: null
on_error: skip
cache: true
