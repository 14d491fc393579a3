"""A study's REPORT.md: the Optuna study beside its MLflow runs (the verdict, the best trials,
the figures, every trial), one helper per report section."""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from snnstudy import best_of, plots, tracking
from snnstudy.errors import ConfigError
from snnstudy.records import (
    ARM_TAG,
    BASELINE_ATTR,
    BASELINE_TAG,
    BEST_CONFIG_ARTIFACT,
    CLASSES_TAG,
    COMMAND_TAG,
    CONFIRM_TAG,
    DUPLICATE_ATTR,
    FOLD_TAG,
    FOLDS_ATTR,
    KIND_TAG,
    STUDY_TAG,
    TEST_ACCURACY,
    TRIAL_TAG,
    VAL_ACCURACY,
    VERDICT_METHOD_TAG,
    VERDICT_TAG,
    VERDICT_TEXT_TAG,
    confirm_metric,
    confirm_text,
    trial_label,
    verdict_metric,
)
from snnstudy.report_common import (
    Records,
    best_run_figures,
    latency_table,
    pct,
    provenance_lines,
    sample_ms,
    save_figure,
)


@dataclass
class _Study:
    """An Optuna study with its MLflow runs: what every section of its report reads."""

    name: str
    study: Any
    url: str
    trials: list
    metrics: list[str]
    fold_runs: dict[str | None, list]  # trial number -> its runs, one per subject fold (fold 0 first)
    confirms: list

    @property
    def n_obj(self) -> int:
        return len(self.study.directions)

    @cached_property
    def by_number(self) -> dict:
        return {t.number: t for t in self.trials}

    @cached_property
    def children(self) -> dict:
        """Trial number -> its first fold's run."""
        return {k: v[0] for k, v in self.fold_runs.items()}

    @cached_property
    def complete(self) -> list:
        from optuna.trial import TrialState

        return [t for t in self.trials if t.state == TrialState.COMPLETE]

    def trained(self, t):
        """The trial whose run holds ``t``'s result: a trial that reused an earlier trial's
        result has no run of its own."""
        return self.by_number.get(t.user_attrs.get(DUPLICATE_ATTR), t)

    def test_of(self, t) -> float | None:
        """The mean over the trial's fold runs (each scores every test recording)."""
        vals = [r.data.metrics[TEST_ACCURACY] for r in self.fold_runs.get(str(self.trained(t).number), [])
                if TEST_ACCURACY in r.data.metrics]
        return float(np.mean(vals)) if vals else None


def study_report(rec: Records, parent, out: Path, command: str, storage: str | None) -> Path:
    """Write OUT/REPORT.md and its figures for the study of run ``parent``."""
    s = _load(rec, parent, storage)
    out.mkdir(parents=True, exist_ok=True)
    figs = _figures(s, out)
    best = _best_trials(s)
    lines = [*_header(rec, parent, s, command), *_answer(rec, parent, s, best, out), *_figure_sections(s, figs),
             *_best_trial_detail(rec, s, best, out), *_trials_table(s)]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _storage_url(parent, override: str | None) -> str:
    if override:
        return override
    url = parent.data.params.get("sweep.storage")
    if not url or "***" in url:
        raise SystemExit("the study's storage URL is not recorded in full (it held a password); "
                         "pass --storage URL")
    return url


def _load(rec: Records, parent, storage: str | None) -> _Study:
    """The study from its Optuna store, its trials' runs and its confirmation runs."""
    import optuna

    name = parent.data.tags[STUDY_TAG]
    url = _storage_url(parent, storage)
    study = optuna.load_study(study_name=name, storage=url)
    trials = study.get_trials(deepcopy=False)
    n_obj = len(study.directions)
    metrics = study.metric_names or _recorded_objectives(parent) or [f"objective {i}" for i in range(n_obj)]
    fold_runs: dict[str | None, list] = {}
    for r in rec.find(f"tags.`{STUDY_TAG}` = '{name}' and tags.`{KIND_TAG}` = 'trial'", order="ASC"):
        fold_runs.setdefault(r.data.tags.get(TRIAL_TAG), []).append(r)
    for runs_ in fold_runs.values():
        runs_.sort(key=lambda r: int(r.data.tags.get(FOLD_TAG, 0)))
    confirms = sorted(rec.find(f"tags.`{STUDY_TAG}` = '{name}' and tags.`{KIND_TAG}` = 'confirm' and "
                               "attributes.status = 'FINISHED'", order="ASC"),
                      key=lambda r: (r.data.tags.get(TRIAL_TAG, ""), int(r.data.tags.get(CONFIRM_TAG, 0)),
                                     int(r.data.tags.get(FOLD_TAG, 0))))
    return _Study(name, study, url, trials, metrics, fold_runs, confirms)


def _figures(s: _Study, out: Path) -> dict[str, str]:
    """Optuna's figures of the study, and our optimisation history (pruned trials and the baseline marked)."""
    import optuna

    figs = {fname: save_figure(fig, out / fname) for fname, fig in plots.optuna_figures(s.study, s.metrics).items()
            if fname != "optimization_history.png"}
    rows = [{"number": t.number, "state": t.state.name.lower(), "baseline": bool(t.user_attrs.get(BASELINE_ATTR)),
             "value": (t.values[0] if t.values else (t.intermediate_values[max(t.intermediate_values)]
                                                     if t.intermediate_values else None))} for t in s.trials]
    maximize = s.study.directions[0] == optuna.study.StudyDirection.MAXIMIZE
    figs["optimization_history.png"] = save_figure(plots.study_history_figure(rows, s.metrics[0], maximize,
                                                                              f"study {s.name}"),
                                                   out / "optimization_history.png")
    return figs


def _best_trials(s: _Study) -> list:
    """The best trial (the Pareto front for several objectives), each as the trial that trained it."""
    best = (s.study.best_trials if s.n_obj > 1 else [s.study.best_trial]) if s.complete else []
    return list({s.trained(t).number: s.trained(t) for t in best}.values())


def _header(rec: Records, parent, s: _Study, command: str) -> list[str]:
    """Title, where the report comes from, the producing command, the study's settings and its
    trials' states and wall time."""
    from optuna.trial import TrialState

    counts = {state.name.lower(): sum(t.state == state for t in s.trials) for state in TrialState}
    wall = [t for t in s.trials if t.datetime_start and t.datetime_complete]
    ends = [t.datetime_complete for t in wall] + [
        dt.datetime.fromtimestamp(r.info.end_time / 1000) for r in s.confirms if r.info.end_time]
    span = (max(ends) - min(t.datetime_start for t in wall)) if wall else None
    runs = list(s.children.values())
    p = parent.data.params
    return [f"# Study `{s.name}`", "",
            f"Written {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC by `{command}` from the Optuna study "
            f"in `{tracking.redact(s.url)}` and the MLflow records at `{tracking.redact(rec.uri)}` "
            f"(parent run `{parent.info.run_id}`).", "", "Produced by:", "", "```bash",
            parent.data.tags.get(COMMAND_TAG, "(command not recorded)"), "```", "",
            *provenance_lines(runs or [parent]),
            f"- arm: {parent.data.tags.get(ARM_TAG, '-')}; objective(s): "
            + ", ".join(f"{m} ({d.name.lower()})" for m, d in zip(s.metrics, s.study.directions, strict=True)),
            f"- sampler {p.get('sweep.sampler', '-')}, pruner {p.get('sweep.pruner', '-')} "
            f"(epochs {p.get('sweep.min_epochs', '-')} to {p.get('sweep.max_epochs', '-')} per trial)",
            f"- trials: {len(s.trials)} ({', '.join(f'{v} {k}' for k, v in counts.items() if v)})"
            + (f"; wall time {span.total_seconds() / 60:.1f} min from the first trial's start to the last "
               "confirmation run's end" if span else ""), ""]


def _answer(rec: Records, parent, s: _Study, best: list, out: Path) -> list[str]:
    """The verdict, how trials were selected, the baseline and best trials, and the recommended
    config (written beside the report)."""
    folds = s.study.user_attrs.get(FOLDS_ATTR)
    lines = ["## The answer", "", *_verdict_lines(parent, s.confirms, folds)]
    lines += [f"Selected on validation ({s.metrics[0]} of "
              + (f"every training recording, pooled over the subject folds {folds}"
                 if folds else "the validation subjects, drawn from the training part")
              + "); test reported once per run, never used for a choice.", ""]
    for t in (t for t in s.trials if t.user_attrs.get(BASELINE_ATTR) and t.values):
        lines += [f"- baseline (the default config, trial {t.number}): {s.metrics[0]} {pct(t.values[0])}, "
                  f"test/accuracy {pct(s.test_of(t))}"]
    for t in best:
        vals = ", ".join(f"{m} {pct(v) if m.endswith('accuracy') else f'{v:.4g}'}"
                         for m, v in zip(s.metrics, t.values, strict=True))
        lines += [f"- best trial {t.number}: {vals}, test/accuracy {pct(s.test_of(t))}; "
                  + ", ".join(f"`{k}={_param(v)}`" for k, v in t.params.items())]
    if not best:
        lines += ["No trial completed."]
    lines.append("")
    best_yaml = rec.text(parent.info.run_id, BEST_CONFIG_ARTIFACT)
    if best_yaml:  # from the store: copied only as the plain config +best_of would train
        where = f"{BEST_CONFIG_ARTIFACT} of run {parent.info.run_id}"
        try:
            best_yaml = best_of.as_yaml(best_of.checked(best_yaml, where, s.name), where)
        except ConfigError as exc:
            return [*lines, f"The recommended config was not copied: {exc}", ""]
        (out / BEST_CONFIG_ARTIFACT).write_text(best_yaml)
        lines += [f"The recommended config in full is [`{BEST_CONFIG_ARTIFACT}`]({BEST_CONFIG_ARTIFACT}); train it "
                  "(on all training subjects with `data.val_subjects=[]`) with", "", "```bash",
                  f"python -m snnstudy --config-dir {out.as_posix()} --config-name best_config", "```", ""]
    return lines


def _figure_sections(s: _Study, figs: dict[str, str]) -> list[str]:
    """The study's figures with their captions: Pareto front, optimisation history, importances."""
    captions = {
        "optimization_history.png": f"{s.metrics[0]} of every trial: dots completed, crosses pruned (at their "
                                    "last reported epoch), the ring the baseline; the line is the best so far.",
        "param_importances.png": f"Parameter importances for {s.metrics[0]} (PED-ANOVA over the {len(s.complete)} "
                                 "completed trials; pruned and failed trials are not counted).",
        "pareto_front.png": "Pareto front of the objectives; highlighted points are non-dominated.",
    }
    lines = []
    for fname in ("pareto_front.png", "optimization_history.png", "param_importances.png"):
        if fname in figs:
            lines += [f"![{fname[:-4]}]({fname})", "", f"*{captions[fname]}*", ""]
    return lines


def _best_trial_detail(rec: Records, s: _Study, best: list, out: Path) -> list[str]:
    """The best trial's curves, confusion matrix and execution time (nothing without its run)."""
    if not (best and str(best[0].number) in s.children):
        return []
    run = s.children[str(best[0].number)]
    n_classes = int(run.data.tags.get(CLASSES_TAG) or 2)
    curves = {f"{run.data.tags[ARM_TAG]}/{split}": [rec.curve(run.info.run_id, f"{split}/accuracy")]
              for split in ("train", "val", "test")}
    f = save_figure(plots.curves_figure(curves, n_classes, f"best trial {best[0].number}"), out / "best_accuracy.png")
    lines = ["## Best trial in detail", "", f"![best trial accuracy per epoch]({f})", "",
             f"*Train, validation and test accuracy per epoch of trial {best[0].number}; dashed: chance.*", "",
             *best_run_figures(rec, run, out, f"trial {best[0].number}")]
    t = rec.latencies(run.info.run_id)
    if t:
        f = save_figure(plots.latency_figure({run.data.tags[ARM_TAG]: t}, sample_ms(run)),
                        out / "best_execution_time.png")
        lines += [f"![execution time]({f})", "", f"*Execution time per {sample_ms(run):.0f} ms test sample "
                  f"of trial {best[0].number} at batch 1 (dense float model); red: real time.*", "",
                  *latency_table(rec, {run.data.tags[ARM_TAG]: [run]}, sample_ms(run)), ""]
    return lines


def _trials_table(s: _Study) -> list[str]:
    """Every trial: its state, objective values (a pruned one's last report), test accuracy and params."""
    from optuna.trial import TrialState

    lines = ["## All trials", "", "Values are the validation objective(s); pruned trials show their last reported "
             "value and epoch. Test accuracy is recorded for every trained run but never read by the study.", "",
             "| trial | state | " + " | ".join(s.metrics) + " | test/accuracy | params |",
             "|---|---|" + "---|" * s.n_obj + "---|---|"]
    for t in s.trials:
        vals = [f"{v:.4g}" for v in t.values] if t.values else ["-"] * s.n_obj
        if t.state == TrialState.PRUNED and t.intermediate_values:
            step = max(t.intermediate_values)
            vals[0] = f"({t.intermediate_values[step]:.4g} @ epoch {step})"
        params = ", ".join(f"{k}={_param(v)}" for k, v in t.params.items())
        lines.append(f"| {t.number} | {trial_label(t)} | " + " | ".join(vals) + f" | {pct(s.test_of(t))} | {params} |")
    return lines


def _verdict_lines(parent, confirms, folds) -> list[str]:
    """The verdict first, then how it was reached: the paired design, the method, its power, and
    each confirmation run's figures (validation pooled over the folds of a seed)."""
    tags, pm, p = parent.data.tags, parent.data.metrics, parent.data.params
    if VERDICT_TAG not in tags:
        return ["No verdict recorded (a study from before verdicts, or one that did not reach its confirmation).", ""]
    text = tags.get(VERDICT_TEXT_TAG, "")
    out = [f"**Verdict: {tags[VERDICT_TAG]}.** {text[:1].upper() + text[1:]}.", ""]
    if confirm_metric("val", "mean") not in pm:
        return out
    n_folds = len(folds) if folds else 1
    out += [f"- design: {tags.get(CONFIRM_TAG, '')}: each re-trained with the same new seeds on the same "
            f"{n_folds} subject fold(s), {p.get('sweep.max_epochs', '-')} epochs a run; paired recording by "
            "recording (best − baseline)",
            f"- method: {tags.get(VERDICT_METHOD_TAG, '-')}"]
    if verdict_metric("val", "detectable") in pm:
        out.append(f"- power: the smallest difference this design detects with 80% power at the 5% level is "
                   f"{100 * pm[verdict_metric('val', 'detectable')]:.1f} points (from the observed spread)")
    out += [f"- validation: best {confirm_text(pm, 'val')}, baseline {confirm_text(pm, 'val', baseline=True)} "
            "(mean ± std over seeds, each seed pooled over the folds)"]
    if verdict_metric("test", "delta_mean") in pm:
        out.append(f"- test, for the record (never used for a choice): best {confirm_text(pm, 'test')}, baseline "
                   f"{confirm_text(pm, 'test', baseline=True)}; Δ {100 * pm[verdict_metric('test', 'delta_mean')]:+.1f} "
                   f"points ({100 * pm[verdict_metric('test', 'ci_low')]:+.1f} to "
                   f"{100 * pm[verdict_metric('test', 'ci_high')]:+.1f})")
    if tags[VERDICT_TAG] != "improved":
        out.append(f"- [`{BEST_CONFIG_ARTIFACT}`]({BEST_CONFIG_ARTIFACT}) is the baseline's config: no trial was "
                   "shown to beat it, so the study recommends keeping it")
    out += ["", "| config | seed | fold | run | val/accuracy | test/accuracy |", "|---|---|---|---|---|---|"]
    for r in confirms:
        t = r.data.tags
        who = f"baseline (trial {t.get(TRIAL_TAG)})" if t.get(BASELINE_TAG) else f"trial {t.get(TRIAL_TAG)}"
        out.append(f"| {who} | {t.get(CONFIRM_TAG)} | {t.get(FOLD_TAG, '-')} | `{r.info.run_id}` | "
                   f"{pct(r.data.metrics.get(VAL_ACCURACY))} | {pct(r.data.metrics.get(TEST_ACCURACY))} |")
    return [*out, ""]


def _recorded_objectives(parent) -> list[str] | None:
    raw = parent.data.params.get("sweep.objectives", "")
    if not raw.startswith("["):
        return None
    return [o["metric"] for o in json.loads(raw.replace("'", '"'))]


def _param(v) -> str:
    """A sampled value as people read it: floats to 4 significant digits."""
    return f"{v:.4g}" if isinstance(v, float) else str(v)
