# @package _global_
# Event binning: time step, spatial downsampling before the network, sample window.
defaults:
  - /sweep_base
  - override /arm: event

train:
  epochs: 10                   # the default recipe's; successive-halving rungs at 1, 3 and 9 epochs
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-event_encoding

sweep:
  name: event_encoding
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  n_workers: 2                 # worker processes on this machine (1 torch thread each on 2 cores)
  cv_folds: loso               # leave-one-subject-out: each fold trains on 3 subjects, as the default run
                               # does (2 folds of 2 subjects at 6 epochs left models at ~40%: power 14 points)
  params:
    encoding.dt_ms: choice(5, 10, 20)
    encoding.event.size: choice([128,128], [64,64])
    encoding.sample_ms: choice(750, 1000, 1500)
    encoding.event.accumulate: choice(binary, count)
