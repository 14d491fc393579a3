# The config a snnstudy study recommends: the baseline (the default config), kept: no configuration beat the baseline with confidence: best (trial 9) -0.2 points (95% CI -4.2 to +3.9) over 3 seeds x 2 folds (431 validation recordings); the baseline is kept
# Train it with
#   python -m snnstudy --config-dir <this folder> --config-name best_config data.root=DIR
data:
  name: utd_mhad
  root: null
  variable: d_depth
  test_subjects:
  - 2
  - 4
  - 6
  - 8
  val_subjects: []
  val_without_test: []
  fps: 30
  actions:
  - swipe_left
  - swipe_right
  - wave
  - clap
  - throw
  - arm_cross
  - basketball_shoot
  - draw_x
  - draw_circle_cw
  - draw_circle_ccw
  - draw_triangle
  - bowling
  - boxing
  - baseball_swing
  - tennis_swing
  - arm_curl
  - tennis_serve
  - push
  - knock
  - catch
  - pickup_throw
  - jog
  - walk
  - sit2stand
  - stand2sit
  - lunge
  - squat
  clip_ms: null
  window_ms: null
  crop: null
  person_crop: true
  person_margin: 0.1
  resize:
  - 32
  - 48
  vocabulary: null
  on_error: skip
  cache: true
encoding:
  dt_ms: 20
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
    - 32
    - 48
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
    shift: 0.05
    scale: 0.05
    stretch: 0.1
    offset: 0.03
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
  input_pool: 1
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
  name: depth
train:
  optimizer: adam
  lr: 0.005
  weight_decay: 0.0
  schedule: cosine
  grad_clip: null
  epochs: 30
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
  experiment: study-utd_depth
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
