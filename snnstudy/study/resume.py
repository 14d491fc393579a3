"""Opening a study again: its name, its MLflow parent run, the lock around creation, the checks that the space and objectives did not change, and the baseline enqueued once."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import optuna

from snnstudy import tracking
from snnstudy.compose import command_overrides
from snnstudy.errors import (
    ConfigError,
    StorageError,
)
from snnstudy.records import (
    ARM_TAG,
    BASELINE_ATTR,
    FOLDS_ATTR,
    INVOCATIONS_ATTR,
    KIND_TAG,
    OBJECTIVES_ATTR,
    PARENT_RUN_ATTR,
    SPACE_ATTR,
    STUDY_TAG,
)
from snnstudy.space import Param, describe, differences, format_value

from .search import baseline_point
from .storage import _beats, make_storage

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# The study command
# --------------------------------------------------------------------------------------------


def _base_overrides(cfg) -> list[str]:
    """The user's overrides, with every interpolation a worker cannot resolve made explicit."""
    return command_overrides({
        "tracking.uri": cfg.tracking.uri,
        "tracking.artifact_root": cfg.tracking.artifact_root,
        "tracking.experiment": cfg.tracking.experiment,
        "cache_dir": cfg.cache_dir,
        "sweep.storage": cfg.sweep.storage,
    })


def study_name(cfg, sweep: Mapping) -> str:
    """The sweep's study name; a smoke study (+debug=smoke) is its own study unless named."""
    from hydra.core.hydra_config import HydraConfig

    name = str(sweep.get("study_name") or sweep["name"])
    named = False
    with contextlib.suppress(ValueError):
        named = any(o.split("=", 1)[0].lstrip("+~") == "sweep.study_name" for o in HydraConfig.get().overrides.task)
    return name if named or "debug" not in cfg else f"{name}-smoke"


def _parent_run(study: optuna.Study, cfg, tracking_cfg) -> str:
    from omegaconf import OmegaConf

    c = tracking.client(tracking_cfg["uri"])
    run_id = study.user_attrs.get(PARENT_RUN_ATTR)
    if run_id:
        with contextlib.suppress(Exception):
            c.update_run(run_id, status="RUNNING")
            return run_id
    exp = tracking.experiment_id(c, tracking_cfg["experiment"], tracking_cfg.get("artifact_root"))
    tags = {STUDY_TAG: study.study_name, ARM_TAG: str(cfg.arm.name), KIND_TAG: "study", **tracking.provenance()}
    run = c.create_run(exp, run_name=study.study_name, tags=tags)
    sweep = {**OmegaConf.to_container(cfg.sweep, resolve=True), "study_name": study.study_name}  # -smoke included
    tracking.log_params(c, run.info.run_id, tracking.flatten({"sweep": sweep}))
    study.set_user_attr(PARENT_RUN_ATTR, run.info.run_id)
    return run.info.run_id


def _lock_path(cfg, name: str) -> Path:
    return Path(str(cfg.cache_dir)).expanduser() / "locks" / f"study-{name}.lock"


def _open_study(name: str, sweep: Mapping, space: Mapping[str, Param], objs, base: Sequence[str], cfg,
                tracking_cfg, folds: list[list[int]] | None = None) -> tuple[optuna.Study, str, int]:
    """Create or resume the study, its parent run and its baseline, once, under a lock, so that
    invocations started together neither crash on a fresh store nor duplicate anything."""
    import sqlalchemy.exc

    try:
        storage = make_storage(sweep["storage"], *_beats(sweep))
        study = optuna.create_study(study_name=name, storage=storage, load_if_exists=True,
                                    directions=[d for _, d in objs])
    except (sqlalchemy.exc.SQLAlchemyError, ImportError, optuna.exceptions.StorageInternalError) as exc:
        raise StorageError(f"sweep.storage={tracking.redact(sweep['storage'])}: cannot open the Optuna "
                           f"storage: {tracking.store_error_text(exc)}"[:2000]) from None
    if list(study.directions) != [optuna.study.StudyDirection[d.upper()] for _, d in objs]:
        raise ConfigError("sweep.study_name", name, "the study exists with other objective directions; "
                          "set sweep.study_name=<new name> to start another")
    stored_space, stored_objs = study.user_attrs.get(SPACE_ATTR), study.user_attrs.get(OBJECTIVES_ATTR)
    current_space, current_objs = describe(space), [m for m, _ in objs]
    if stored_space is not None and stored_space != current_space:
        raise ConfigError("sweep.study_name", name, "the stored study searched another space ("
                          + "; ".join(differences(stored_space, current_space))
                          + "); set sweep.study_name=<new name> to start another")
    if stored_objs is not None and stored_objs != current_objs:
        raise ConfigError("sweep.study_name", name, f"the stored study optimised {stored_objs}, this sweep "
                          f"{current_objs}; set sweep.study_name=<new name> to start another")
    stored_folds = study.user_attrs.get(FOLDS_ATTR, "unset")
    if stored_space is not None and stored_folds != "unset" and stored_folds != folds:
        raise ConfigError("sweep.study_name", name, f"the stored study validated on the subject folds {stored_folds}, "
                          f"this sweep on {folds}; set sweep.study_name=<new name> to start another")
    if stored_space is None:
        study.set_user_attr(SPACE_ATTR, current_space)
        study.set_user_attr(OBJECTIVES_ATTR, current_objs)
        study.set_user_attr(FOLDS_ATTR, folds)
    study.set_metric_names(current_objs)  # optuna-dashboard labels the objectives by their metric
    invocation = int(study.user_attrs.get(INVOCATIONS_ATTR, 0))
    study.set_user_attr(INVOCATIONS_ATTR, invocation + 1)
    parent = _parent_run(study, cfg, tracking_cfg)
    if not any(t.user_attrs.get(BASELINE_ATTR) for t in study.get_trials(deepcopy=False)):
        point, why = baseline_point(space, base)
        if point is None:
            log.warning("study %s: no baseline trial, the default config is not in the space (%s)", name, why)
        else:
            study.enqueue_trial(point, user_attrs={BASELINE_ATTR: True})
            log.info("study %s: trial 0 is the baseline (the default config): %s", name,
                     " ".join(f"{k}={format_value(v)}" for k, v in point.items()))
    return study, parent, invocation
