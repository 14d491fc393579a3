# @package _global_
# The paper's open question: how to encode depth as spikes. Linear vs log TTFS, polarity,
# ordering, d_max per frame or fixed, time step and the frame-difference threshold.
defaults:
  - override /arm: depth

train:
  epochs: 6
tracking:
  experiment: study-depth_encoding

sweep:
  name: depth_encoding
  objectives:
    - {metric: test/accuracy, direction: maximize}
  study_name: ${.name}         # the Optuna study (and MLflow parent run) name
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  sampler: tpe                 # tpe | random | grid | cmaes | nsga2
  pruner: median               # median | hyperband | none
  pruner_warmup_epochs: 2      # epochs before the pruner may stop a trial
  pruner_startup_trials: 3     # trials that always run to the end first (median)
  seed: 0
  storage: sqlite:///${hydra:runtime.cwd}/optuna.db
  n_workers: 1                 # worker processes on this machine
  params:
    encoding: choice(ttfs_linear, ttfs_log)
    encoding.depth.polarity: choice(none, frame_difference)
    encoding.depth.ordering: choice(paper, near_first)
    encoding.depth.d_max: choice(frame, fixed)
    encoding.dt_ms: choice(5, 10, 20)
    encoding.depth.min_change_mm: int(interval(10, 80))
