# @package sweep
# What every study shares (conf/sweep/*.yaml start from it and set name, trials, budget, params).
objectives:                  # selected on validation; a test/* objective is refused
  - {metric: val/accuracy, direction: maximize}
study_name: ${.name}         # the Optuna study (and MLflow parent run) name
sampler: tpe                 # tpe | random | grid | cmaes | nsga2
pruner: successive_halving   # successive_halving | hyperband (both over epochs) | median | none
min_epochs: 1                # the smallest budget a trial gets before the pruner may stop it
max_epochs: ${train.epochs}  # the largest: every trial trains at most train.epochs
reduction_factor: 3          # the best third of the trials at a rung go on to the next
cv_folds: 2                  # training subjects cut into folds, one model per fold and trial, every
                             # recording validated once (loso: a fold per subject; null: data.val_subjects)
confirm_seeds: 3             # the baseline and the best re-trained with these new seeds on every fold
confirm_top_k: 1             # best trials confirmed against the baseline (> 1: Bonferroni intervals)
seed: 0
timeout_s: null              # no new trial starts after this many seconds (then: confirmation)
storage: sqlite:///${hydra:runtime.cwd}/optuna.db   # postgresql+psycopg2://... or journal:///local/path.log
n_workers: 2                 # worker processes (local; capped at the cores) or SLURM jobs (slurm); 2 x 1
                             # thread beat 1 x 2 threads by 34% (python -m snnstudy.bench --study, docs/core.md)
heartbeat_s: 10              # a running trial's heartbeat; one silent for grace_s is failed and re-run
grace_s: 30
oversubscribe: false         # local: start n_workers even beyond the cores (else capped at them)
register_model: null         # a name: register the confirmed best's MLflow model under it
launcher: local              # local: worker processes here | slurm: SLURM jobs through submitit
slurm:                       # sweep.launcher=slurm only (docs/cluster.md)
  partition: null            # null: the cluster's default partition
  time_min: 60               # each job's time limit; SLURM warns it signal_delay_s before
  signal_delay_s: 90         # the worker re-queues its trial and ends on that warning
  cpus_per_task: 1           # = the torch threads of each worker
  mem_gb: 4
  gpus_per_task: 0           # >= 1: train.device=cuda
  account: null
  qos: null
  array_parallelism: null    # the most array tasks running at once (null: all of them)
  setup: []                  # shell lines run before each job (module load ..., source venv/bin/activate)
  additional: {}             # any other sbatch option, e.g. {constraint: a100, exclude: node7}
  wait: true                 # false: submit and return; the same command later collects and confirms
  poll_s: 10                 # seconds between looks at the study and the queue while waiting
