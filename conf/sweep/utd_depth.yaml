# @package _global_
# The UTD-MHAD depth recipe (+experiment=utd_depth, its baseline) searched over its own knobs:
#   python -m snnstudy +sweep=utd_depth data.root=DIR
# DIR needs only the training subjects 1, 3, 5, 7: the study never reads a test subject. Each
# trial trains one model per subject fold of those four and is scored on every recording of
# them; the best is confirmed against the recipe with new seeds on the same folds, and the
# verdict says whether it beats the recipe (sweeps/utd_depth_study/REPORT.md).
defaults:
  - /sweep_base
  - /experiment: utd_depth

data:
  val_without_test: []         # the folds hold the validation subjects out
train:
  epochs: 30                   # the recipe's (= sweep.max_epochs); one successive-halving rung, at 10
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-utd_depth

sweep:
  name: utd_depth
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 1200              # no new trial starts after 20 min; confirmation (12 runs of 30 epochs) takes
                               # about 30 min on 2 cores
  min_epochs: 10               # the pruner keeps the best third at epoch 10; those train all 30. (Rungs at
                               # 3, 9 and 27 let only the baseline finish: 16 trials, 15 pruned, no verdict)
  n_workers: 2
  params:                      # the recipe's own value first in each list (the baseline, trial 0)
    data.person_margin: choice(0.1, 0.05, 0.2)     # the crop's margin (each value decodes once)
    encoding.dt_ms: choice(20, 40)                  # (10 ms: twice the steps, twice the time: no room in 60 min)
    train.lr: choice(0.005, 0.0025, 0.01)
    encoding.augment.shift: choice(0.05, 0, 0.1)
    encoding.augment.scale: choice(0.05, 0, 0.1)
    encoding.augment.stretch: choice(0.1, 0, 0.2)
    encoding.augment.drop: choice(0, 0.05)
    topology.conv1.channels: choice(16, 24)
    topology.dense: choice(512, 256)
