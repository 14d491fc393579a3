"""The printed summary and the parent run's figures: the best trials and the verdict first."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from pathlib import Path

import optuna
from optuna.trial import TrialState

from snnstudy import tracking
from snnstudy.records import (
    BASELINE_ATTR,
    BEST_PREFIX,
    DUPLICATE_ATTR,
    TRIALS_CSV,
    confirm_text,
    trial_label,
)
from snnstudy.space import format_value

log = logging.getLogger(__name__)


def _confirmed_lines(best: dict) -> list[str]:
    m, comp = best["metrics"], best.get("comparison")
    lines = [f"confirmed over seeds {best['seeds']} x {best['folds']} fold(s): trial {best['trial']} val accuracy "
             f"{confirm_text(m, 'val')}, test {confirm_text(m, 'test')}; baseline val "
             f"{confirm_text(m, 'val', baseline=True)}, test {confirm_text(m, 'test', baseline=True)}"]
    if comp is not None:
        lines.append(f"method: {comp.method()}; the smallest difference this design detects (80% power): "
                     f"{100 * comp.detectable:.1f} points")
    if best.get("test_comparison") is not None:
        lines.append(f"test, for the record (never used for a choice): {best['test_comparison'].points()}")
    return lines


def _completed(study) -> bool:
    return any(t.state == TrialState.COMPLETE for t in study.get_trials(deepcopy=False))


# --------------------------------------------------------------------------------------------
# The best trials of the search
# --------------------------------------------------------------------------------------------


def _best_trials(study: optuna.Study) -> list:
    """The best trial (each Pareto-front trial for several objectives), resolved to the trial
    that trained when the best reused an earlier result."""
    trials = study.get_trials(deepcopy=False)
    best = study.best_trials if len(study.directions) > 1 else [study.best_trial]
    by_number = {t.number: t for t in trials}
    out = [by_number.get(t.user_attrs.get(DUPLICATE_ATTR), t) for t in best]
    return list({t.number: t for t in out}.values())


# --------------------------------------------------------------------------------------------
# The printed summary
# --------------------------------------------------------------------------------------------


def report(study: optuna.Study, parent: str, tracking_cfg: Mapping, objs, best: dict | None = None) -> None:
    """Print the confirmed best and all trials; log figures and a CSV to the parent run."""
    import tempfile

    trials = study.get_trials(deepcopy=False)
    metrics = ", ".join(m for m, _ in objs)
    print(f"\nstudy {study.study_name}: {len(trials)} trials ({metrics}; selected on validation, test reported once)")
    print(f"{'trial':>5} {'values':<18} {'state':<24} params")
    for t in trials:
        vals = "" if t.values is None else " ".join(f"{v:.4f}" for v in t.values)
        params = " ".join(f"{k}={format_value(v)}" for k, v in t.params.items())
        print(f"{t.number:>5} {vals:<18} {trial_label(t):<24} {params}")
    if not _completed(study):
        print("no trial completed")
        return
    if best:
        print(f"verdict: {best['text']}")
        for line in _confirmed_lines(best) if best["metrics"] else []:
            print(f"  {line}")
    for t in _best_trials(study):
        who = " (the baseline)" if t.user_attrs.get(BASELINE_ATTR) else ""
        print(f"search's best (its own run, before confirmation): trial {t.number}{who} values {t.values} "
              f"params {t.params}")
    c = tracking.client(tracking_cfg["uri"])
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / TRIALS_CSV
        study.trials_dataframe().to_csv(csv, index=False)
        c.log_artifact(parent, str(csv))
    if len(objs) == 1 and math.isfinite(study.best_value):
        c.log_metric(parent, f"{BEST_PREFIX}{objs[0][0]}", float(study.best_value))
    _log_figures(study, parent, c, objs)


def _log_figures(study, parent, c, objs) -> None:
    import matplotlib.pyplot as plt

    from snnstudy.plots import optuna_figures

    for fname, fig in optuna_figures(study, [m for m, _ in objs]).items():
        c.log_figure(parent, fig, fname)
        plt.close(fig)
