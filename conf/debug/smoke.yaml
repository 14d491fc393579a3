# @package _global_
# A run of under 3 minutes on 2 CPU cores: tiny dataset, short samples, 2 epochs.
defaults:
  - /DebugSchema@debug   # types of the debug.* keys (snnstudy/schema.py)
  - _self_

data:
  n_subjects: 3
  test_subjects: [2]
  val_subjects: [1]            # a training subject held out for validation
  trials: 2
  duration_ms: 600
  render_hz: 250
encoding:
  sample_ms: 600
  dt_ms: 10
debug:
  epochs: 2                  # also caps each arm of a pipeline (+experiment=...)
train:
  epochs: ${debug.epochs}
  latency_samples: 3
tracking:
  experiment: snnstudy-smoke
