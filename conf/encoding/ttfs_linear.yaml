# Spike encodings of both sensors. Time base shared by both modalities:
dt_ms: 10                    # simulation step (paper: 1 ms; 10 ms keeps CPU runs short)
sample_ms: 1500              # sample window from the recording's start (paper: 2000 ms)
# Events -> (2 [OFF, ON], H, W, T), spikes used directly.
event_size: [128, 128]       # (width, height) given to the network
event_accumulate: binary     # binary | count (events per pixel and bin)
# Depth -> time-to-first-spike, the paper's t_s = (1 - d/d_max) / fps.
depth_size: [160, 120]       # (width, height) given to the network
transform: linear            # linear | log
ordering: paper              # paper (far first, as the formula gives) | near_first
d_max: frame                 # frame (max depth of each frame, the paper) | fixed
d_max_mm: 4000               # used when d_max=fixed
polarity: frame_difference   # none (1 channel) | frame_difference (OFF/ON from depth changes)
min_change_mm: 30            # smallest depth change that counts for frame_difference
window_ms: null              # TTFS window; null = 1/fps (the paper's T_s)
