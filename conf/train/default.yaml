defaults:
  - /TrainSchema@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

optimizer: adam              # adam | adamw | sgd (snnstudy.train.OPTIMIZERS)
lr: 0.01                     # paper: 0.05
weight_decay: 0.0
schedule: cosine             # cosine (decay to 0 over the epochs) | none (snnstudy.train.SCHEDULES)
grad_clip: null              # max gradient norm; null = no clipping
epochs: 10                   # >= 1
batch_size: 8
seed: 0
device: auto                 # auto (CUDA when present) | cpu | cuda | cuda:N
num_threads: null            # torch CPU threads; null = torch's default
loss:
  true_rate: 0.2             # SpikeRate target of the labelled class
  false_rate: 0.03           # ... and of the others
latency_samples: 20          # test samples timed at batch 1 after training
test_every: 1                # score the test split (for the record) every N epochs and at the last;
                             # null: at the last only (studies: a pruned trial never reads test data)
