# @package _global_
# Event binning: time step, spatial downsampling before the network, sample window.
defaults:
  - override /arm: event

train:
  epochs: 6
tracking:
  experiment: study-event_encoding

sweep:
  name: event_encoding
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
    encoding.dt_ms: choice(5, 10, 20)
    encoding.event.size: choice([128,128], [64,64])
    encoding.sample_ms: choice(750, 1000, 1500)
    encoding.event.accumulate: choice(binary, count)
