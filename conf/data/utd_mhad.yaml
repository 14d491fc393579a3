# UTD-MHAD depth (Kinect v1): point root at the folder of aA_sS_tT_depth.mat files.
name: utd_mhad
root: ${oc.env:SNNSTUDY_UTD_MHAD_ROOT,null}   # folder of aA_sS_tT_depth.mat files (or set the env var)
variable: d_depth
test_subjects: [2, 4, 6, 8]  # standard cross-subject split: odd subjects train, even test
fps: 30
actions: [swipe_left, swipe_right, wave, clap, throw, arm_cross, basketball_shoot, draw_x,
          draw_circle_cw, draw_circle_ccw, draw_triangle, bowling, boxing, baseball_swing,
          tennis_swing, arm_curl, tennis_serve, push, knock, catch, pickup_throw, jog, walk,
          sit2stand, stand2sit, lunge, squat]
window_ms: null
crop: null                  # [x0, y0, width, height]
resize: null                # [width, height]: scale to this (e.g. the network input) before caching
vocabulary: null
on_error: skip
cache: true
