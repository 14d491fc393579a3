# Events binned onto the simulation grid: (2 [OFF, ON], H, W, T).
defaults:
  - /EventBinnedConfig@_here_
  - _self_

name: binned                 # snnstudy.encoding.ENCODERS["event"]
size: [128, 128]             # (width, height) given to the network
accumulate: binary           # binary | count (events per pixel and bin)
