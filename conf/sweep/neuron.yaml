# @package _global_
# CUBA LIF neuron and surrogate gradient around the paper's values (on the event arm, the
# fastest to train).
defaults:
  - /sweep_base
  - override /arm: event

train:
  epochs: 10                   # the default recipe's; successive-halving rungs at 1, 3 and 9 epochs
  test_every: null             # test scored at a run's last epoch only: a pruned trial reads no test data
tracking:
  experiment: study-neuron

sweep:
  name: neuron
  n_trials: 12                 # total over every run of this command (resume continues)
  timeout_s: 2700              # no new trial starts after this many seconds
  n_workers: 2                 # worker processes on this machine (1 torch thread each on 2 cores)
  cv_folds: loso               # leave-one-subject-out: each fold trains on 3 subjects, as the default run
                               # does (2 folds of 2 subjects at 6 epochs left models at ~40%: power 14 points)
  params:
    neuron.threshold: interval(0.5, 2.0)
    neuron.voltage_decay: interval(0.05, 0.6)
    neuron.current_decay: interval(0.2, 1.0)
    neuron.tau_grad: tag(log, interval(0.01, 0.3))
    neuron.scale_grad: interval(0.5, 5.0)
    neuron.dropout: interval(0.0, 0.3)
