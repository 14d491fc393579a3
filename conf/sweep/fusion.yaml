# @package _global_
# Fusion: start from the trained arms or from scratch, frozen extractors or not, and lr.
# "arms" uses the newest finished event and depth runs of the main experiment: train them
# first (python -m snnstudy arm=event; python -m snnstudy arm=depth).
defaults:
  - /sweep_base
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
  n_trials: 10                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  params:
    arm.init.source: choice(arms, scratch)
    arm.freeze_extractors: choice(true, false)
    train.lr: tag(log, interval(0.001, 0.05))
