# UTD Kinect-V2 action dataset (Chen 2016): aA_sS_tT_depth_K2.mat, (424, 512, F) uint16 mm.
name: utd_kinect2
root: ${oc.env:SNNSTUDY_UTD_KINECT2_ROOT,null}   # folder of aA_sS_tT_depth_K2.mat files
variable: depth_K2
test_subjects: [2, 4, 6]     # cross-subject: odd subjects train, even test
val_subjects: [5]            # validation: one of the training subjects ([] = no validation)
val_without_test: []         # with val_subjects [] and no test subject under root: validate on these
fps: 30
# Only a1 and a10 are verified; a2-a9 are placeholders: replace them with the release's names.
actions: [right_hand_high_wave, action_2, action_3, action_4, action_5, action_6, action_7,
          action_8, action_9, hand_clap]
clip_ms: null               # keep only the first clip_ms of each sample (null = all)
window_ms: null             # deprecated name of clip_ms (accepted with a warning for one release)
crop: null
person_crop: false          # true: crop each recording to the box its person fills (+ person_margin of it
person_margin: 0.1          # on each side), to resize's aspect ratio, before resizing and caching
resize: [160, 120]          # [width, height]: scale down to this before caching (the network's depth
                            # input, encoding.depth.size; null keeps the full frames)
vocabulary: null
on_error: skip
cache: true
