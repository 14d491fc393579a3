# The depth-camera network (TTFS-encoded depth).
defaults:
  - /_schema/arm/arm@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

name: depth
