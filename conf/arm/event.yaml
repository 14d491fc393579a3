# The event-camera network.
defaults:
  - /_schema/arm/arm@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

name: event
