# @package _global_
# Two objectives: accuracy up, latency per sample down. The result is a Pareto front
# (no pruning: Optuna prunes single-objective studies only).
defaults:
  - override /arm: event

train:
  epochs: 5
tracking:
  experiment: study-accuracy_latency

sweep:
  name: accuracy_latency
  objectives:
    - {metric: test/accuracy, direction: maximize}
    - {metric: latency/sample_ms, direction: minimize}
  study_name: ${.name}         # the Optuna study (and MLflow parent run) name
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  sampler: nsga2               # tpe | random | grid | cmaes | nsga2
  pruner: none                 # median | hyperband | none
  pruner_warmup_epochs: 2      # epochs before the pruner may stop a trial
  pruner_startup_trials: 3     # trials that always run to the end first (median)
  seed: 0
  storage: sqlite:///${hydra:runtime.cwd}/optuna.db
  n_workers: 1                 # worker processes on this machine
  params:
    topology.conv1.channels: choice(4, 8, 16)
    topology.conv2.channels: choice(8, 16, 32)
    topology.dense: choice(64, 128, 256, 512)
    encoding.dt_ms: choice(10, 20)
    encoding.event.size: choice([128,128], [64,64])
