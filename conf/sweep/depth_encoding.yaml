# @package _global_
# The paper's open question: how to encode depth as spikes. Linear vs log TTFS, polarity,
# ordering, d_max per frame or fixed, time step and the frame-difference threshold.
defaults:
  - override /arm: depth

train:
  epochs: 9                    # = sweep.max_epochs; successive-halving rungs at 1, 3 and 9 epochs
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-depth_encoding

sweep:
  name: depth_encoding
  objectives:                  # selected on validation; a test/* objective is refused
    - {metric: val/accuracy, direction: maximize}
  study_name: ${.name}         # the Optuna study (and MLflow parent run) name
  n_trials: 24                 # total over every run of this command (resume continues)
  timeout_s: 900               # no new trial starts after this many seconds (then: confirmation)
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
  n_workers: 2                 # worker processes on this machine (1 torch thread each on 2 cores)
  oversubscribe: false         # true: start n_workers even beyond the cores (else capped at them)
  register_model: null         # a name: register the confirmed best's MLflow model under it
  params:
    encoding: choice(ttfs_linear, ttfs_log)
    encoding.depth.polarity: choice(none, frame_difference)
    encoding.depth.ordering: choice(paper, near_first)
    encoding.depth.d_max: choice(frame, fixed)
    encoding.dt_ms: choice(5, 10, 20)
    encoding.depth.min_change_mm: int(interval(10, 80))
