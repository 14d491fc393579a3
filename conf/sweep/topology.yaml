# @package _global_
# Topology: channels and kernels of both convolutions and the dense width (event arm).
defaults:
  - /sweep_base
  - override /arm: event

train:
  epochs: 6
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-topology

sweep:
  name: topology
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  params:
    topology.conv1.channels: choice(8, 16, 32)
    topology.conv1.kernel: choice(3, 5, 7)
    topology.conv2.channels: choice(16, 32, 64)
    topology.conv2.kernel: choice(3, 5)
    topology.dense: choice(128, 256, 512)
