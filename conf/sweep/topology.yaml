# @package _global_
# Topology: channels and kernels of both convolutions and the dense width (event arm).
defaults:
  - override /arm: event

train:
  epochs: 6
tracking:
  experiment: study-topology

sweep:
  name: topology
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
    topology.conv1.channels: choice(8, 16, 32)
    topology.conv1.kernel: choice(3, 5, 7)
    topology.conv2.channels: choice(16, 32, 64)
    topology.conv2.kernel: choice(3, 5)
    topology.dense: choice(128, 256, 512)
