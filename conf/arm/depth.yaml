# The depth-camera network (TTFS-encoded depth).
defaults:
  - /ArmSchema@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

name: depth
