# The embedded synchronized event + depth gesture dataset (generated, cached in cache_dir).
name: synthetic
seed: 0
n_subjects: 6
test_subjects: [4, 5]        # cross-subject split, as in the real datasets
val_subjects: [3]            # a training subject held out for validation (studies select on it); [] = none
trials: 5                    # per subject and class
classes:
  - right_hand_wave
  - left_hand_wave
  - hand_clapping
  - right_arm_clockwise
  - right_arm_counter_clockwise
  - swipe_left
  - swipe_right
  - push
  - arm_cross
  - throw
duration_ms: 1500
event_size: [128, 128]       # event camera (width, height)
depth_size: [160, 120]       # depth camera (width, height)
fps: 30                      # depth frame rate
render_hz: 500               # how finely the event camera's scene is rendered
contrast: 0.2                # log-intensity contrast threshold
contrast_mismatch: 0.04      # per-pixel threshold spread (relative std)
refractory_us: 1000
noise_rate_hz: 0.2           # background activity per pixel
depth_noise: 0.0006          # sigma = depth_noise * z^2 (z in metres)
depth_dropout: 0.02          # fraction of random missing depth returns
depth_range_mm: 4000
baseline_m: 0.06             # depth camera beside the event camera
workers: null                # generator processes; null = all cores
