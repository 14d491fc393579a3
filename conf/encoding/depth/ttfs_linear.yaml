# Depth -> time-to-first-spike inside each frame's window, the paper's t_s = (1 - d/d_max) / fps.
defaults:
  - /DepthTTFSConfig@_here_
  - _self_

name: ttfs                   # snnstudy.encoding.ENCODERS["depth"]
size: [160, 120]             # (width, height) given to the network
transform: linear            # linear | log
ordering: paper              # paper (far first, as the formula gives) | near_first
d_max: frame                 # frame (max depth of each frame, the paper) | fixed
d_max_mm: 4000               # used when d_max=fixed
polarity: frame_difference   # none (1 channel) | frame_difference (OFF/ON from depth changes)
min_change_mm: 30            # smallest depth change that counts for frame_difference
window_ms: null              # TTFS window; null = 1/fps (the paper's T_s)
timing: start                # start (frames at their own times; sample_ms cuts the rest) | fit (each
                             # recording's frames spread evenly over sample_ms: the whole gesture, any length)
                             # | resample (sample_ms * fps frames picked evenly from the whole recording)
