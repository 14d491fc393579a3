# Spike encodings of both sensors: the time base they share, then one encoder per modality,
# each picked from its subgroup (encoding/event=..., encoding/depth=...) and by name from
# snnstudy.encoding.ENCODERS (encoding.event.name, encoding.depth.name).
defaults:
  - /EncodingSchema@_here_
  - event: binned              # events -> (2 [OFF, ON], H, W, T), spikes used directly
  - depth: ttfs_linear         # depth -> time-to-first-spike, the paper's t_s = (1 - d/d_max) / fps
  - _self_

dt_ms: 10                    # simulation step (paper: 1 ms; 10 ms keeps CPU runs short)
sample_ms: 1500              # sample window from the recording's start (paper: 2000 ms), >= dt_ms
cache_spikes: true           # deterministic encodings are kept (bit-packed, in memory) after their first
                             # epoch instead of re-encoded every epoch (UTD-MHAD, one core: 44 -> 28 s an epoch)
cache_spikes_mib: 1024       # ... up to this much for all splits; past it the rest are encoded every epoch
augment:                     # training only, on the encoded spikes; 0 = off. Never a mirror: it would
  shift: 0                   # turn swipe_left into swipe_right. shift: largest fraction of width/height
  scale: 0                   # zoom in or out by up to this fraction
  stretch: 0                 # play slower or faster by up to this fraction
  offset: 0                  # start earlier or later by up to this fraction of the window
  drop: 0                    # remove each spike with this probability (depth holes)
