# Two feature extractors (event, depth) of the same topology, concatenated before the
# final two dense layers.
defaults:
  - /FusionArmSchema@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

name: fusion
init:
  source: arms               # arms: start the extractors from trained event/depth runs | scratch
  # Each: a checkpoint path (model.pt), an MLflow run id, or "latest" (the newest finished
  # run of that arm, outside studies, in init.experiment).
  event: latest
  depth: latest
  experiment: null           # where "latest" looks; null = tracking.experiment
freeze_extractors: false     # train only the fusion head
