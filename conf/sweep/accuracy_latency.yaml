# @package _global_
# Two objectives: accuracy up, latency per sample down. The result is a Pareto front
# (no pruning: Optuna prunes single-objective studies only).
defaults:
  - /sweep_base
  - override /arm: event

train:
  epochs: 5
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-accuracy_latency

sweep:
  name: accuracy_latency
  objectives:                  # selected on validation; a test/* objective is refused
    - {metric: val/accuracy, direction: maximize}
    - {metric: latency/sample_ms, direction: minimize}
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  sampler: nsga2               # tpe | random | grid | cmaes | nsga2
  pruner: none                 # Optuna cannot prune several objectives
  params:
    topology.conv1.channels: choice(4, 8, 16)
    topology.conv2.channels: choice(8, 16, 32)
    topology.dense: choice(64, 128, 256, 512)
    encoding.dt_ms: choice(10, 20)
    encoding.event.size: choice([128,128], [64,64])
