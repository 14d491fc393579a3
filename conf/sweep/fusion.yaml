# @package _global_
# Fusion: start from the trained arms or from scratch, frozen extractors or not, and lr.
# "arms" uses the newest finished event and depth runs of the main experiment: train them
# first (python -m snnstudy arm=event; python -m snnstudy arm=depth).
defaults:
  - override /arm: fusion

arm:
  init:
    experiment: snnstudy
train:
  epochs: 5
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-fusion

sweep:
  name: fusion
  objectives:                  # selected on validation; a test/* objective is refused
    - {metric: val/accuracy, direction: maximize}
  study_name: ${.name}         # the Optuna study (and MLflow parent run) name
  n_trials: 10                 # total over every run of this command (resume continues)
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
    arm.init.source: choice(arms, scratch)
    arm.freeze_extractors: choice(true, false)
    train.lr: tag(log, interval(0.001, 0.05))
