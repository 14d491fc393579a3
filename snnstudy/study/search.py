"""What a study searches and how: the space checked against the config, the baseline point, the objectives, the subject folds, and the samplers and pruners (one registry each)."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna

from snnstudy import verdict
from snnstudy.compose import compose
from snnstudy.errors import (
    ConfigError,
)
from snnstudy.records import (
    TEST_PREFIX,
)
from snnstudy.registry import Registry, typed_config
from snnstudy.space import Param, default_point, format_value

log = logging.getLogger(__name__)


#: Keys that do not change what a trial computes: where it is recorded, the study's own settings.
_NOT_FINGERPRINTED = ("tracking", "cache_dir", "sweep")

SAMPLERS: Registry = Registry("sampler", "sweep.sampler")
PRUNERS: Registry = Registry("pruner", "sweep.pruner")


# --------------------------------------------------------------------------------------------
# Samplers and pruners: one factory each, registered by name
# --------------------------------------------------------------------------------------------


@SAMPLERS.register("tpe")
def _tpe(space, seed):
    return optuna.samplers.TPESampler(seed=seed)


@SAMPLERS.register("random")
def _random(space, seed):
    return optuna.samplers.RandomSampler(seed=seed)


class _AskTellGrid(optuna.samplers.GridSampler):
    """Optuna's grid sampler calls ``study.stop()`` once the grid is used up, which only works
    inside ``study.optimize``. Our ask/tell loop asks ``is_exhausted`` before each ask instead.
    With several workers, each shuffles the grid with the study's own seed (make_sampler), so a
    grid id names the same point in all of them, and each takes the first point nobody has: a
    point already queued with fixed params (the baseline) counts as taken."""

    def after_trial(self, study, trial, state, values) -> None:
        pass

    def _get_unvisited_grid_ids(self, study) -> list[int]:
        taken = set()
        for t in study._storage.get_all_trials(study._study_id, deepcopy=False):
            fixed = t.system_attrs.get("fixed_params")
            if fixed and "grid_id" not in t.system_attrs:
                taken.add(tuple(fixed.get(name) for name in self._param_names))
        return [i for i in super()._get_unvisited_grid_ids(study) if tuple(self._all_grids[i]) not in taken]

    def before_trial(self, study, trial) -> None:
        if "grid_id" in trial.system_attrs or "fixed_params" in trial.system_attrs:
            return  # a queued trial (the baseline, a re-run) keeps its own params
        free = self._get_unvisited_grid_ids(study) or list(range(len(self._all_grids)))
        study._storage.set_trial_system_attr(trial._trial_id, "search_space", self._search_space)
        study._storage.set_trial_system_attr(trial._trial_id, "grid_id", min(free))


@SAMPLERS.register("grid")
def _grid(space, seed):
    return _AskTellGrid({k: p.grid() for k, p in space.items()}, seed=seed)


@SAMPLERS.register("cmaes")
def _cmaes(space, seed):
    return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)


@SAMPLERS.register("nsga2")
def _nsga2(space, seed):
    return optuna.samplers.NSGAIISampler(seed=seed)


def sampler_seed(seed: int | None, invocation: int, worker: int) -> int | None:
    """Each worker of each invocation draws its own points: the same command from scratch gives
    the same trials, while a resumed or concurrently started invocation explores new ones."""
    if seed is None:
        return None
    return int(np.random.SeedSequence([int(seed), int(invocation), int(worker)]).generate_state(1)[0])


def make_sampler(sweep: Mapping, space: Mapping[str, Param], worker: int, invocation: int = 0):
    if sweep["sampler"] == "grid":  # one order of the grid for every worker and invocation
        return SAMPLERS.get("grid")(space, sweep.get("seed"))
    return SAMPLERS.get(sweep["sampler"])(space, sampler_seed(sweep.get("seed"), invocation, worker))


@PRUNERS.register("none")
def _no_pruner(sweep, epochs):
    return optuna.pruners.NopPruner()


@PRUNERS.register("median")
def _median(sweep, epochs):
    return optuna.pruners.MedianPruner(n_startup_trials=int(sweep.get("pruner_startup_trials", 3)),
                                       n_warmup_steps=int(sweep.get("min_epochs") or 1))


@PRUNERS.register("successive_halving")
def _successive_halving(sweep, epochs):
    """One bracket of successive halving over epochs: every trial gets min_epochs, the best third
    of those that reached a rung go on to reduction_factor times as many, up to train.epochs."""
    return optuna.pruners.SuccessiveHalvingPruner(min_resource=int(sweep.get("min_epochs") or 1),
                                                  reduction_factor=int(sweep.get("reduction_factor") or 3))


@PRUNERS.register("hyperband")
def _hyperband(sweep, epochs):
    """Successive halving over epochs: every trial gets min_epochs, a third of them 3x that, ..."""
    return optuna.pruners.HyperbandPruner(min_resource=int(sweep.get("min_epochs") or 1), max_resource=epochs,
                                          reduction_factor=int(sweep.get("reduction_factor") or 3))


def make_pruner(sweep: Mapping, epochs: int, n_objectives: int):
    pruner = PRUNERS.get(sweep["pruner"])
    if n_objectives > 1:  # Optuna cannot prune multi-objective studies
        return optuna.pruners.NopPruner()
    return pruner(sweep, epochs)


def objectives(sweep: Mapping) -> list[tuple[str, str]]:
    out = []
    for o in sweep["objectives"]:
        metric, d = str(o["metric"]), o.get("direction", "maximize")
        if d not in ("maximize", "minimize"):
            raise ConfigError("sweep.objectives", d, "a direction must be maximize or minimize")
        if metric.startswith(TEST_PREFIX):
            raise ConfigError("sweep.objectives", metric,
                              "a study selects on the validation split, never on test data (test/* "
                              "metrics are recorded once per run, for the report); use val/"
                              + metric[len(TEST_PREFIX):])
        out.append((metric, d))
    if not out:
        raise ConfigError("sweep.objectives", [], "name at least one metric, e.g. val/accuracy")
    return out


@dataclass
class SweepConfig:
    """Every key of the ``sweep`` node (conf/sweep_base.yaml holds the defaults, conf/sweep/NAME.yaml
    a study's own): a key not here is refused, since a misspelt one would be ignored. The values'
    ranges are checked by ``check_sweep``, which knows ``train.epochs`` too."""

    name: Any = None
    params: Any = None  # the search space: {config key: choice(...) | interval(...) | ...}
    n_trials: Any = None
    objectives: Any = None
    study_name: Any = None
    sampler: Any = None
    pruner: Any = None
    pruner_startup_trials: Any = None
    min_epochs: Any = None
    max_epochs: Any = None
    reduction_factor: Any = None
    cv_folds: Any = None
    confirm_seeds: Any = None
    confirm_top_k: Any = None
    seed: Any = None
    timeout_s: Any = None
    storage: Any = None
    n_workers: Any = None
    heartbeat_s: Any = None
    grace_s: Any = None
    oversubscribe: Any = None
    register_model: Any = None
    launcher: Any = None
    slurm: Any = None


def check_sweep(sweep: Mapping, epochs: int) -> None:
    """Every study setting checked before any study, run or data exists."""
    typed_config(SweepConfig, sweep, "sweep", "a study")

    def integer(key, low, allow_none=False):
        v = sweep.get(key)
        if v is None and allow_none:
            return
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ConfigError(f"sweep.{key}", v, f"an integer >= {low}" + (" or null" if allow_none else ""))

    integer("n_trials", 1)
    integer("n_workers", 1)
    integer("confirm_seeds", 0, allow_none=True)
    integer("confirm_top_k", 1, allow_none=True)
    k = sweep.get("cv_folds")
    if k is not None and k != "loso" and (isinstance(k, bool) or not isinstance(k, int) or k < 2):
        raise ConfigError("sweep.cv_folds", k, "an integer >= 2 (subject folds), loso (one fold per training "
                                               "subject), or null (validate on data.val_subjects)")
    integer("min_epochs", 1, allow_none=True)
    integer("max_epochs", 1, allow_none=True)
    t = sweep.get("timeout_s")
    if t is not None and (isinstance(t, bool) or not isinstance(t, int | float) or t <= 0):
        raise ConfigError("sweep.timeout_s", t, "seconds > 0, or null")
    if sweep.get("max_epochs") is not None and int(sweep["max_epochs"]) != epochs:
        raise ConfigError("sweep.max_epochs", sweep["max_epochs"], f"must equal train.epochs ({epochs}), the "
                          "epochs a trial trains at most (leave sweep.max_epochs at its default ${train.epochs})")
    if int(sweep.get("min_epochs") or 1) > epochs:
        raise ConfigError("sweep.min_epochs", sweep["min_epochs"], f"at most train.epochs ({epochs})")
    SAMPLERS.get(sweep["sampler"]), PRUNERS.get(sweep["pruner"])
    objectives(sweep)


def study_folds(cfg, sweep: Mapping) -> tuple[list[list[int]] | None, str]:
    """(the subject folds of ``sweep.cv_folds``, the key that holds a fold out), or (None, key)
    for the configured validation split. The data source names the training subjects; the test
    subjects are never among them."""
    from snnstudy.data import arm_data, training_subjects, val_key

    key = val_key(cfg.data, str(cfg.arm.name))
    k = sweep.get("cv_folds")
    if k is None:
        return None, key
    subjects = training_subjects(arm_data(cfg.data, str(cfg.arm.name)))
    n = len(subjects) if k == "loso" else int(k)
    if len(subjects) < 2 or n > len(subjects):
        raise ConfigError("sweep.cv_folds", k, f"at most the number of training subjects ({len(subjects)}: "
                                               f"{subjects}), and there must be two or more")
    return verdict.subject_folds(subjects, n), key


def validate_space(space: Mapping[str, Param], base_overrides: Sequence[str]) -> None:
    """Compose once per categorical option (and once for each range end) so an unknown key or
    option, or a value its schema refuses (``encoding.dt_ms: choice(0, -1)``), fails before any
    trial starts, naming it. A value refused only through another key (a kernel too large for
    the input size, say) may still be valid beside other points of the space, and is left to
    its trial."""
    from snnstudy.validate import validate

    compose(base_overrides)
    for p in space.values():
        values = [format_value(x) for x in (p.choices if p.kind == "categorical" else (p.low, p.high))]
        for value in values:
            try:
                cfg = compose([*base_overrides, f"{p.key}={value}"])
            except Exception as exc:
                raise ValueError(f"sweep.params.{p.key}={value}: {exc}") from exc
            if p.kind != "categorical" and not _exists(cfg, p.key):
                raise ValueError(f"sweep.params.{p.key}: no such key in the config")
            try:
                validate(cfg)
            except ConfigError as exc:
                if exc.key == p.key:
                    raise ConfigError(f"sweep.params.{p.key}", value, exc.allowed) from None


def _exists(cfg, key: str) -> bool:
    from omegaconf import OmegaConf

    return OmegaConf.select(cfg, key, default="__missing__", throw_on_missing=False) != "__missing__"


def baseline_point(space: Mapping[str, Param], base_overrides: Sequence[str]) -> tuple[dict | None, str]:
    """The composed default configuration as a point of the space (group keys by their choice)."""
    from omegaconf import OmegaConf

    cfg = compose(base_overrides, return_hydra_config=True)
    choices = dict(cfg.hydra.runtime.choices)

    def lookup(key):
        if key in choices or key.replace(".", "/") in choices:
            return choices.get(key, choices.get(key.replace(".", "/")))
        v = OmegaConf.select(cfg, key, default=None)
        return OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v

    return default_point(space, lookup)
