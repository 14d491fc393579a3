# The paper's SCNN: input pool, conv, pool, conv, pool, dense, dense (n_classes).
# Sized from the input resolution; a pool of 1 means no pooling layer.
defaults:
  - /TopologySchema@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

input_pool: 4                # not stated in the paper; 4 maps DVS 128x128 to 32x32
conv1: {channels: 16, kernel: 5}
pool1: 2
conv2: {channels: 32, kernel: 3}
pool2: 2
dense: 512
# Init scale of conv/dense weights (lava's weight_scale; torch's default init times this).
# At 1 sparse spike inputs leave the deeper layers silent at init and training stalls.
weight_scale: 4.0
