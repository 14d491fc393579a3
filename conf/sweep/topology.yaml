# @package _global_
# Topology: channels and kernels of both convolutions and the dense width (event arm).
defaults:
  - override /arm: event

train:
  epochs: 6
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-topology

sweep:
  name: topology
  objectives:                  # selected on validation; a test/* objective is refused
    - {metric: val/accuracy, direction: maximize}
  study_name: ${.name}         # the Optuna study (and MLflow parent run) name
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  sampler: tpe                 # tpe | random | grid | cmaes | nsga2
  pruner: successive_halving   # successive_halving | hyperband (both over epochs) | median | none
  min_epochs: 1                # the smallest budget a trial gets before the pruner may stop it
  max_epochs: ${train.epochs}  # the largest: every trial trains at most train.epochs
  reduction_factor: 3          # the best third of the trials at a rung go on to the next
  cv_folds: 2                  # training subjects cut into folds, one model per fold and trial, every
                               # recording validated once (loso: a fold per subject; null: data.val_subjects)
  confirm_seeds: 3             # the baseline and the best re-trained with these new seeds on every fold
  confirm_top_k: 1             # best trials confirmed against the baseline (> 1: Bonferroni intervals)
  seed: 0
  storage: sqlite:///${hydra:runtime.cwd}/optuna.db
  n_workers: 1                 # worker processes on this machine
  oversubscribe: false         # true: start n_workers even beyond the cores (else capped at them)
  register_model: null         # a name: register the confirmed best's MLflow model under it
  params:
    topology.conv1.channels: choice(8, 16, 32)
    topology.conv1.kernel: choice(3, 5, 7)
    topology.conv2.channels: choice(16, 32, 64)
    topology.conv2.kernel: choice(3, 5)
    topology.dense: choice(128, 256, 512)
