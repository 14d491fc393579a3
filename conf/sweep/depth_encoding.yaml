# @package _global_
# The paper's open question: how to encode depth as spikes. Linear vs log TTFS, polarity,
# ordering, d_max per frame or fixed, time step and the frame-difference threshold.
defaults:
  - /sweep_base
  - override /arm: depth

train:
  epochs: 9                    # = sweep.max_epochs; successive-halving rungs at 1, 3 and 9 epochs
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-depth_encoding

sweep:
  name: depth_encoding
  n_trials: 24                 # total over every run of this command (resume continues)
  timeout_s: 900               # no new trial starts after this many seconds (then: confirmation)
  n_workers: 2                 # worker processes on this machine (1 torch thread each on 2 cores)
  params:
    encoding: choice(ttfs_linear, ttfs_log)
    encoding.depth.polarity: choice(none, frame_difference)
    encoding.depth.ordering: choice(paper, near_first)
    encoding.depth.d_max: choice(frame, fixed)
    encoding.dt_ms: choice(5, 10, 20)
    encoding.depth.min_change_mm: int(interval(10, 80))
