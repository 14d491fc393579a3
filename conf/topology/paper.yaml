# The paper's SCNN: input pool, conv, pool, conv, pool, dense, dense (n_classes).
# Sized from the input resolution; a pool of 1 means no pooling layer.
input_pool: 4                # not stated in the paper; 4 maps DVS 128x128 to 32x32
conv1: {channels: 16, kernel: 5}
pool1: 2
conv2: {channels: 32, kernel: 3}
pool2: 2
dense: 512
