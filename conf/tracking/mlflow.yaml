# MLflow records. The URI is absolute so runs land beside where the command was started.
defaults:
  - /TrackingSchema@_here_   # types and fixed choices (snnstudy/schema.py)
  - _self_

uri: sqlite:///${hydra:runtime.cwd}/mlflow.db
artifact_root: ${hydra:runtime.cwd}/mlruns
experiment: snnstudy
run_name: null
log_model: true
best_of: null                # set by +best_of=NAME (the study whose recommended config is trained)
