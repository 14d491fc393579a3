# The config a snnstudy study recommends: the baseline (the default config): the baseline stayed best: no trial other than the default config completed; the baseline is kept
# Train it with
#   python -m snnstudy --config-dir <this folder> --config-name best_config
data:
  name: synthetic
  seed: 0
  n_subjects: 6
  test_subjects:
  - 4
  - 5
  val_subjects:
  - 3
  trials: 5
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
  event_sensor_size:
  - 128
  - 128
  depth_sensor_size:
  - 160
  - 120
  event_size: null
  depth_size: null
  fps: 30
  render_hz: 500
  contrast: 0.2
  contrast_mismatch: 0.04
  refractory_us: 1000
  noise_rate_hz: 0.2
  depth_noise: 0.0006
  depth_dropout: 0.02
  depth_range_mm: 4000
  baseline_m: 0.06
  workers: null
encoding:
  dt_ms: 10
  sample_ms: 1500
  event:
    name: binned
    size:
    - 128
    - 128
    accumulate: binary
  depth:
    name: ttfs
    size:
    - 160
    - 120
    transform: linear
    ordering: paper
    d_max: frame
    d_max_mm: 4000
    polarity: frame_difference
    min_change_mm: 30
    window_ms: null
    timing: start
  cache_spikes: true
  cache_spikes_mib: 1024
  augment:
    shift: 0
    scale: 0
    stretch: 0
    offset: 0
    drop: 0
neuron:
  name: cuba
  threshold: 1.25
  current_decay: 1.0
  voltage_decay: 0.3
  tau_grad: 0.03
  scale_grad: 3.0
  dropout: 0.1
  mode: float
  norm: mean_only
topology:
  input_pool: 4
  conv1:
    channels: 16
    kernel: 5
    padding: null
  pool1: 2
  conv2:
    channels: 32
    kernel: 3
    padding: null
  pool2: 2
  dense: 512
  weight_scale: 4.0
arm:
  name: event
train:
  optimizer: adam
  lr: 0.01
  weight_decay: 0.0
  schedule: cosine
  grad_clip: null
  epochs: 10
  batch_size: 8
  seed: 0
  device: auto
  num_threads: null
  loss:
    true_rate: 0.2
    false_rate: 0.03
  latency_samples: 20
  test_every: null
tracking:
  uri: sqlite:///${hydra:runtime.cwd}/mlflow.db
  artifact_root: ${hydra:runtime.cwd}/mlruns
  experiment: study-neuron
  run_name: null
  log_model: true
  best_of: null
cache_dir: ${oc.env:SNNSTUDY_CACHE_DIR,'~/.cache/snnstudy'}
hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  output_subdir: null
