# UTD-MHAD depth (Kinect v1): point root at the folder of aA_sS_tT_depth.mat files.
name: utd_mhad
root: ${oc.env:SNNSTUDY_UTD_MHAD_ROOT,null}   # folder of aA_sS_tT_depth.mat files (or set the env var)
variable: d_depth
test_subjects: [2, 4, 6, 8]  # standard cross-subject split: odd subjects train, even test
val_subjects: [7]           # validation: one of the training subjects 1/3/5/7 ([] = no validation)
val_without_test: []        # with val_subjects [] and no test subject under root: validate on these
fps: 30
actions: [swipe_left, swipe_right, wave, clap, throw, arm_cross, basketball_shoot, draw_x,
          draw_circle_cw, draw_circle_ccw, draw_triangle, bowling, boxing, baseball_swing,
          tennis_swing, arm_curl, tennis_serve, push, knock, catch, pickup_throw, jog, walk,
          sit2stand, stand2sit, lunge, squat]
clip_ms: null               # keep only the first clip_ms of each sample (null = all)
window_ms: null             # deprecated name of clip_ms (accepted with a warning for one release)
crop: null                  # [x0, y0, width, height]
person_crop: false          # true: crop each recording to the box its person fills (+ person_margin of it
person_margin: 0.1          # on each side), to resize's aspect ratio, before resizing and caching
resize: [160, 120]          # [width, height]: scale down to this before caching (the network's depth
                            # input, encoding.depth.size; null keeps the full frames)
vocabulary: null
on_error: skip
cache: true
