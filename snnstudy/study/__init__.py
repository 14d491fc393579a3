"""Studies: Optuna searches over Hydra-composed configs, recorded as MLflow parent + child runs.

Why our own loop (and not hydra-optuna-sweeper): it pins optuna < 3, waits for the slowest trial
of each batch, cannot prune and loses its counts on resume. Here each worker asks for one trial
at a time, composes its config with Hydra's compose API, trains it (reporting the validation
objective every epoch to the pruner) and tells the result. The study lives in an Optuna RDB
storage (sqlite by default, PostgreSQL to scale out), so running the same command again resumes
it, and several workers, invocations or machines cooperate on it. Heartbeats let a killed
worker's trial be failed and re-run with the same parameters.

What a study answers, and how it stays honest:
- trials are chosen and pruned on ``val/*`` only (the validation subjects of the training part);
  a ``test/*`` objective is refused;
- trial 0 is the composed default configuration (the baseline), so the best is never below it;
- epochs are the budget of a successive-halving (Hyperband) pruner between ``sweep.min_epochs``
  and ``sweep.max_epochs``;
- with ``sweep.cv_folds``, the training subjects are cut into folds and each trial trains one
  model per fold; its objective pools the validation recordings of every fold (the pruner reads
  the first fold, epoch by epoch);
- the best trials and the baseline are re-trained with the same ``sweep.confirm_seeds`` new seeds
  on the same folds, and the paired differences decide the verdict (snnstudy.confirm): it leads
  the summary, and the config it keeps is saved.

The package, one step per module: ``search`` (space, baseline point, objectives, folds, samplers
and pruners), ``storage`` (the Optuna store and its heartbeat), ``signals``, ``workers`` (one
trial at a time), ``resume`` (opening a study again), ``summary`` and ``command`` (the whole
study, then confirmation by ``snnstudy.confirm``).
"""

import warnings

import optuna

# Heartbeats, fail_stale_trials and the matplotlib plots are "experimental" in Optuna 5: we
# rely on them knowingly, so their warnings are noise in every worker's log.
warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
# We beat the heartbeat ourselves around ask/tell (see storage._Heartbeat), which Optuna cannot see.
warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used with Study.optimize")

from snnstudy.space import format_value, parse_space  # noqa: E402

from .command import optimize  # noqa: E402
from .resume import study_name  # noqa: E402
from .search import (  # noqa: E402
    PRUNERS,
    SAMPLERS,
    baseline_point,
    check_sweep,
    make_pruner,
    make_sampler,
    objectives,
    sampler_seed,
    study_folds,
    validate_space,
)
from .signals import Interrupted  # noqa: E402
from .storage import counted, make_storage  # noqa: E402
from .workers import Pruned, WorkerSpec, _requeue, pooled_value, slurm_job, worker_loop  # noqa: E402

__all__ = ["PRUNERS", "SAMPLERS", "Interrupted", "Pruned", "WorkerSpec", "baseline_point", "check_sweep", "counted",
           "format_value", "make_pruner", "make_sampler", "make_storage", "objectives", "optimize", "parse_space",
           "pooled_value", "sampler_seed", "slurm_job", "study_folds", "study_name", "validate_space", "worker_loop",
           "_requeue"]
