# MLflow records. The URI is absolute so runs land beside where the command was started.
uri: sqlite:///${hydra:runtime.cwd}/mlflow.db
artifact_root: ${hydra:runtime.cwd}/mlruns
experiment: snnstudy
run_name: null
log_model: true
