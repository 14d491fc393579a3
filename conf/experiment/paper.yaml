# @package _global_
# Steffen et al. 2023, "Efficient Gesture Recognition on Spiking Convolutional Networks Through
# Sensor Fusion of Event-Based and Depth Data": the event arm, then the depth arm, then the
# fusion arm initialised from both (python -m snnstudy +experiment=paper data.root=...).
# "paper:" marks a value the paper states; "chosen:" one it leaves open, with the reason.
# Every value stays overridable; put +debug=smoke last to shrink it.
defaults:
  - override /data: paper            # paper: DVS-Gesture, UTD-MHAD, UTD Kinect-V2, own bags
  - override /encoding: ttfs_linear  # paper: linear time-to-first-spike
  - override /neuron: cuba
  - override /topology: paper

encoding:
  dt_ms: 1                     # paper: SLAYER's 1 ms step
  sample_ms: 2000              # paper: 2000 ms sequences
  depth:
    transform: linear          # paper: t_s = (1 - d/d_max) / fps
    polarity: frame_difference # paper: ON where depth grows, OFF where it shrinks
    window_ms: null            # paper: T_s = 1 / fps
    d_max: frame               # chosen: d_max per frame, as the paper's formula reads
    ordering: paper

neuron:
  threshold: 1.25              # paper
  voltage_decay: 0.3           # paper
  current_decay: 1.0           # paper
  dropout: 0.1                 # paper
  norm: mean_only              # paper: "mean batch norm"
  mode: exact                  # chosen: the paper trained with lava-dl; exact reproduces its
                               # fixed-point numerics (neuron.mode=float trains faster)
  tau_grad: 0.03               # chosen: lava-dl tutorials' surrogate (its default (1, 1) is
  scale_grad: 3.0              # nearly flat and deep layers do not train)

topology:
  input_pool: 4                # chosen: 4 maps DVS 128x128 to 32x32 (the paper gives no size)
  conv1: {channels: 16, kernel: 5}   # chosen: lava-dl's DVS-Gesture example sizes
  pool1: 2
  conv2: {channels: 32, kernel: 3}
  pool2: 2
  dense: 512

train:
  lr: 0.05                     # paper
  optimizer: adam              # chosen: lava-dl's examples train SLAYER nets with Adam
  schedule: cosine             # chosen: the paper names no schedule; a constant 0.05 with Adam
                               # swings between epochs on the embedded data, cosine settles it
  batch_size: 8                # chosen: fits a 2 s, 1 ms sample batch in any GPU's memory
  loss:                        # paper: SpikeRate loss
    true_rate: 0.2             # chosen: lava-dl's DVS-Gesture example values
    false_rate: 0.03

data:
  duration_ms: 2000            # with data=synthetic: generate 2 s recordings like the paper's

tracking:
  experiment: paper

pipeline:
  name: paper                  # the MLflow parent run; the same command resumes it
  arms: [event, depth, fusion]
  epochs:                      # paper: 100 per single modality, 200 for fusion
    event: ${oc.select:debug.epochs,100}     # (+debug=smoke sets debug.epochs)
    depth: ${oc.select:debug.epochs,100}
    fusion: ${oc.select:debug.epochs,200}
  seeds: [0]                   # chosen: one pipeline; pipeline.seeds=[0,1,2] gives mean +- std
