# Two feature extractors (event, depth) of the same topology, concatenated before the
# final two dense layers.
name: fusion
init:
  # Each: a checkpoint path (model.pt), an MLflow run id, "latest" (the newest finished
  # run of that arm in this experiment), or null to start from scratch.
  event: null
  depth: null
freeze_extractors: false
