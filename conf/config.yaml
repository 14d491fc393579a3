# snnstudy: the root config. Every group below can be swapped on the command line
# (`arm=depth`, `encoding=ttfs_log`) and every key overridden (`train.epochs=3`).
defaults:
  - data: synthetic
  - encoding: ttfs_linear
  - neuron: cuba
  - topology: paper
  - arm: event
  - train: default
  - tracking: mlflow
  - _self_

# Where generated / decoded datasets are cached (shared by every run and working directory).
cache_dir: ${oc.env:SNNSTUDY_CACHE_DIR,'~/.cache/snnstudy'}

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  # No .hydra/ copy of the overrides: they may hold database passwords. The run's resolved
  # config (passwords masked) is written beside its outputs and logged to MLflow instead.
  output_subdir: null
  help:
    app_name: snnstudy
    header: |
      ${hydra.help.app_name}: train and study spiking CNNs on event, depth and fused gesture data.

      python -m snnstudy                       train the default arm on the embedded dataset
      python -m snnstudy arm=depth train.epochs=3
      python -m snnstudy arm=fusion arm.init.event=latest arm.init.depth=latest
      python -m snnstudy +debug=smoke          a run of under 3 minutes
      python -m snnstudy --cfg job             print the composed config
    footer: |
      Records go to ./mlflow.db (browse with: mlflow ui --backend-store-uri sqlite:///$$PWD/mlflow.db).
      Run outputs go to ./outputs; the dataset cache to ${cache_dir}.
