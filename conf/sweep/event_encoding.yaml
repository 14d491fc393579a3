# @package _global_
# Event binning: time step, spatial downsampling before the network, sample window.
defaults:
  - /sweep_base
  - override /arm: event

train:
  epochs: 6
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-event_encoding

sweep:
  name: event_encoding
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  n_workers: 2                 # worker processes on this machine (1 torch thread each on 2 cores)
  params:
    encoding.dt_ms: choice(5, 10, 20)
    encoding.event.size: choice([128,128], [64,64])
    encoding.sample_ms: choice(750, 1000, 1500)
    encoding.event.accumulate: choice(binary, count)
