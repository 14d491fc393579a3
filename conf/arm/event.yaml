# The event-camera network.
defaults:
  - /ArmSchema@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

name: event
