# @package _global_
# The depth arm on UTD-MHAD (Chen, Jafari, Kehtarnavaz, ICIP 2015), cross-subject, 27 actions:
#   python -m snnstudy +experiment=utd_depth data.root=DIR
# trains on subjects 1, 3, 5, 7 and tests on 2, 4, 6, 8. With only the training half under DIR it
# validates on subject 7 instead (data.val_without_test) and says the test subjects are missing.
# Every choice was made on validation alone: train on subjects 1, 3, 5, validate on 7 (108
# recordings, so one recording is 0.9 points), one seed, one core; "val" figures below are the
# last epoch's, step by step from the default depth run. Table, curves and commands:
# sweeps/utd_depth/REPORT.md. One run, no pipeline.
defaults:
  - override /data: utd_mhad
  - override /arm: depth
  - override /encoding: ttfs_linear

data:
  val_subjects: []             # all four training subjects train once the settings are chosen ...
  val_without_test: [7]        # ... unless the test half is missing: then validate on 7 (the
                               # subject every step below was chosen on)
  person_crop: true            # chosen: crop each recording to the box its person fills (UTD's frames
  person_margin: 0.1           # hold only the person, 8% of the pixels): val 41.7% -> 54.6% at 10
                               # epochs (best epoch 46.3 -> 63.9%), the largest single gain
  resize: [32, 48]             # chosen: the crop, portrait, at the network input (cache 90 MB instead
                               # of 1.1 GB for the training half; the default's 160x120 pooled by 4 gave
                               # the person about 8x21 inputs, this gives it about 28x44)

encoding:
  dt_ms: 20                    # chosen: 20 ms steps: val 54.6% -> 64.8% (10 epochs) and half the time
                               # per epoch (35 -> 17 s on one core); a person's depth range puts each
                               # frame's TTFS spikes in its first 20 ms anyway
  sample_ms: 1500              # kept: the window from the start. timing=fit (frames spread over the
  depth:                       # window) gave val 17.6% against 41.7% (default run, 10 epochs) and
    timing: start              # timing=resample 59.3% against 64.8% (crop + 20 ms, 10 epochs)
    size: [32, 48]             # = data.resize: no resize in the encoder
    polarity: frame_difference # kept: the default's ON/OFF depth changes (the motion)
  augment:                     # chosen, training only, light: val 69.4% -> 72.2% (30 epochs, lr 0.005;
    shift: 0.05                # mean of the last 5 epochs 65.2% -> 70.0%); without it training
    scale: 0.05                # reached 98.5% (overfit). A stronger one (shift 0.08, scale 0.1,
    stretch: 0.1               # stretch 0.15, offset 0.05, drop 0.1) underfit: train 60.4%, val
    offset: 0.03               # 63.0% (30 epochs, lr 0.01). No mirror: it would turn swipe_left
    drop: 0                    # into swipe_right. Spike drop (holes) was only in the strong one
  cache_spikes: true           # every epoch after the first reads the kept spikes (44 -> 28 s an epoch
                               # for the default depth run on the training half, one core)

topology:
  input_pool: 1                # chosen with the crop: the 32x48 crop is the input, no pooling

train:
  lr: 0.005                    # chosen: val 69.4% against 67.6% at 0.01 (30 epochs, no augmentation),
                               # and steadier: its last 10 epochs stay >= 61%, 0.01 fell to 37% once
  epochs: 30                   # chosen: 30 epochs: val 64.8% at 10 -> 67.6% at 30 (lr 0.01, no
                               # augmentation); 7:42 on one core for the training half, 1.0 GiB peak
  schedule: cosine             # kept: the default, decays to 0 over the epochs

tracking:
  experiment: utd_depth
