"""`python -m snnstudy.report NAME`: a study's or a pipeline's REPORT.md and figures, redrawn from
the MLflow (and Optuna) records into ``sweeps/NAME/``.

Everything in a report comes from the records, never from the process that trained, so a
report can be regenerated at any time and on any machine that sees the same stores.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from snnstudy import plots, tracking
from snnstudy.records import (
    ARM_TAG,
    BASELINE_ATTR,
    BASELINE_TAG,
    BEST_CONFIG_ARTIFACT,
    CLASSES_ARTIFACT,
    CLASSES_TAG,
    COMMAND_TAG,
    COMMIT_TAG,
    CONFIRM_TAG,
    CONFUSION_CSV,
    DATA_TAG,
    DUPLICATE_ATTR,
    FOLD_TAG,
    FOLDS_ATTR,
    KIND_TAG,
    LATENCY_ARTIFACT,
    LATENCY_EVENT_ARTIFACT,
    LATENCY_EVENT_BACKEND_TAG,
    LATENCY_EVENT_MS,
    LATENCY_LOAD_TAG,
    LATENCY_SAMPLE_MS,
    LATENCY_THREADS_TAG,
    MACHINE_TAG,
    PIPELINE_TAG,
    SEED_TAG,
    STUDY_TAG,
    TEST_ACCURACY,
    TRAIN_ACCURACY,
    TRIAL_TAG,
    VAL_ACCURACY,
    VAL_LOSS,
    VERDICT_METHOD_TAG,
    VERDICT_TAG,
    VERDICT_TEXT_TAG,
    confirm_metric,
    confirm_text,
    trial_label,
    verdict_metric,
)
from snnstudy.schema import ArmName

log = logging.getLogger(__name__)
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per figure is noise

#: The paper's Fig. 5 figures (mean accuracies over runs) and its deployment result.
PAPER = {
    ("core", "event"): (0.88, 0.9148),
    ("core", "fusion"): (0.8667, 0.80),
    ("core", "depth"): (0.4679, 0.4568),
    ("extended", "event"): (0.794, 0.7138),
    ("extended", "fusion"): (0.5473, 0.589),
    ("extended", "depth"): (0.2678, 0.2809),
}
PAPER_DEPLOYMENT = "39.55% accuracy and 2.02 s mean execution time per 2 s sample on a Jetson Xavier AGX"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _mean_std(vals) -> str:
    if not vals:
        return "-"
    a = np.asarray(vals, float)
    return f"{100 * a.mean():.1f} ± {100 * a.std(ddof=1):.1f}%" if a.size > 1 else f"{100 * a[0]:.1f}%"


class Records:
    """Read access to one MLflow store, across its experiments."""

    def __init__(self, uri: str):
        self.uri = uri
        self.c = tracking.client(uri)
        self.experiments = [e.experiment_id for e in self.c.search_experiments()]
        self._texts: dict[tuple[str, str], str | None] = {}  # a finished run's artifacts do not change

    def find(self, flt: str, order: str = "DESC"):
        if not self.experiments:
            return []
        return self.c.search_runs(self.experiments, flt, order_by=[f"attributes.start_time {order}"],
                                  max_results=5000)

    def curve(self, run_id: str, key: str) -> list[float]:
        hist = sorted(self.c.get_metric_history(run_id, key), key=lambda m: m.step)
        return [m.value for m in hist]

    def text(self, run_id: str, name: str) -> str | None:
        """An artifact's text, downloaded once per report (None: an old run without it)."""
        if (run_id, name) not in self._texts:
            with tempfile.TemporaryDirectory() as tmp:
                try:
                    self._texts[run_id, name] = Path(self.c.download_artifacts(run_id, name, tmp)).read_text()
                except Exception:
                    self._texts[run_id, name] = None
        return self._texts[run_id, name]

    def confusion(self, run_id: str):
        cm, classes = self.text(run_id, CONFUSION_CSV), self.text(run_id, CLASSES_ARTIFACT)
        if cm is None:
            return None, None
        m = np.asarray([[int(v) for v in row.split(",")] for row in cm.strip().splitlines()])
        names = classes.strip().splitlines() if classes else [str(i) for i in range(len(m))]
        return m, names

    def latencies(self, run_id: str, artifact: str = LATENCY_ARTIFACT) -> list[float]:
        t = self.text(run_id, artifact)
        return [float(v) for v in t.split()] if t else []


#: The two engines a run times each test sample with (batch 1), by artifact.
ENGINES = {LATENCY_ARTIFACT: "dense float model (torch)",
           LATENCY_EVENT_ARTIFACT: "event-driven exact engine"}


def latency_table(rec: Records, runs_by_arm: dict[str, list], sample_ms: float) -> list[str]:
    """Per arm and engine: mean, p95 and real-time factor over every timed sample, with the
    conditions the runs recorded (threads, load average, the event engine's back end)."""
    lines = ["| arm | engine | samples | mean ms | p95 ms | × real time | threads | load average |",
             "|---|---|---|---|---|---|---|---|"]
    for arm, rs in runs_by_arm.items():
        threads = sorted({r.data.tags.get(LATENCY_THREADS_TAG, "?") for r in rs})
        load = sorted({r.data.tags.get(LATENCY_LOAD_TAG, "?") for r in rs})
        for artifact, engine in ENGINES.items():
            t = [v for r in rs for v in rec.latencies(r.info.run_id, artifact)]
            if not t:
                continue
            a = np.asarray(t)
            if artifact == LATENCY_EVENT_ARTIFACT:
                engine += f" ({', '.join(sorted({r.data.tags.get(LATENCY_EVENT_BACKEND_TAG, '?') for r in rs}))})"
            lines.append(f"| {arm} | {engine} | {len(a)} | {a.mean():.1f} | {np.percentile(a, 95):.1f} | "
                         f"{sample_ms / a.mean():.1f} | {', '.join(threads)} | {'; '.join(load)} |")
    return lines


# --------------------------------------------------------------------------------------------
# Shared pieces
# --------------------------------------------------------------------------------------------


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path.name


def _provenance(runs) -> list[str]:
    def values(tag):
        return sorted({r.data.tags.get(tag, "unknown") for r in runs})

    return [
        f"- data: {', '.join(values(DATA_TAG))}",
        f"- machine: {'; '.join(values(MACHINE_TAG))}",
        f"- commit: {', '.join(values(COMMIT_TAG))}",
    ]


def _best_run_figures(rec: Records, run, out: Path, label: str, chosen_on: str = "") -> list[str]:
    lines = []
    cm, classes = rec.confusion(run.info.run_id)
    if cm is not None:  # a run without test recordings (a release's training half) scored validation
        split = "test" if TEST_ACCURACY in run.data.metrics else "validation"
        name = _save(plots.confusion_figure(cm, classes, f"{label}, {split}"), out / "confusion_best.png")
        lines += [f"![confusion matrix of the best run]({name})", "",
                  f"*Confusion matrix on the {split} split of the best run{chosen_on} ({label}, run "
                  f"`{run.info.run_id}`); counts in the cells, colour = fraction of the true class.*", ""]
    return lines


def _sample_ms(run) -> float:
    return float(run.data.params.get("encoding.sample_ms", "nan"))


# --------------------------------------------------------------------------------------------
# Pipelines
# --------------------------------------------------------------------------------------------


def pipeline_report(rec: Records, parent, out: Path, command: str) -> Path:
    name = parent.data.tags[PIPELINE_TAG]
    children = rec.find(tracking.child_filter(parent.info.run_id), order="ASC")
    runs: dict[str, dict[str, object]] = {str(a): {} for a in ArmName}
    for r in children:  # the newest finished run per (arm, seed)
        runs.setdefault(r.data.tags[ARM_TAG], {})[r.data.tags.get(SEED_TAG, "0")] = r
    runs = {a: list(rs.values()) for a, rs in runs.items() if rs}
    if not runs:
        raise SystemExit(f"pipeline {name!r} (run {parent.info.run_id}) has no finished arm runs yet")
    all_runs = [r for rs in runs.values() for r in rs]
    n_classes = int(all_runs[0].data.tags.get(CLASSES_TAG) or 0) or len(
        (rec.text(all_runs[0].info.run_id, CLASSES_ARTIFACT) or "x").split())
    vocab = all_runs[0].data.params.get("data.vocabulary", "")
    data_name = all_runs[0].data.params.get("data.name", "")
    paper_set = vocab if vocab in ("core", "extended") else None

    curves = {}
    for arm, rs in runs.items():
        for split in ("train", "val", "test"):
            curves[f"{arm}/{split}"] = [rec.curve(r.info.run_id, f"{split}/accuracy") for r in rs]
    out.mkdir(parents=True, exist_ok=True)
    f_curves = _save(plots.curves_figure(curves, n_classes, f"pipeline {name}: accuracy per epoch"),
                     out / "accuracy_per_epoch.png")
    # the best run is picked on validation (the test split only scores it); without validation, on test
    if all(VAL_ACCURACY in r.data.metrics for r in all_runs):  # ties: the lower validation loss
        best = max(all_runs, key=lambda r: (r.data.metrics[VAL_ACCURACY], -r.data.metrics.get(VAL_LOSS, 0.0)))
        chosen_on = " (highest final validation accuracy)"
    else:
        best = max(all_runs, key=lambda r: r.data.metrics.get(TEST_ACCURACY, -1))
        chosen_on = " (highest final test accuracy: not every run held a validation split out)"
    times = {arm: [t for r in rs for t in rec.latencies(r.info.run_id)] for arm, rs in runs.items()}
    sample_ms = _sample_ms(best)
    f_lat = _save(plots.latency_figure(times, sample_ms, "execution time per sample"), out / "execution_time.png")

    lines = [f"# Pipeline `{name}`", "",
             f"Written {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC by `{command}` from the MLflow "
             f"records at `{tracking.redact(rec.uri)}` (pipeline run `{parent.info.run_id}`).", "",
             "Produced by:", "", "```bash", parent.data.tags.get(COMMAND_TAG, "(command not recorded)"), "```",
             "", *_provenance(all_runs), f"- seeds: {sorted({r.data.tags.get(SEED_TAG, '0') for r in all_runs})}",
             f"- classes: {n_classes} ({data_name}{', ' + vocab if vocab else ''})", "",
             "## Accuracy beside the paper's", "",
             "Ours: the final epoch's accuracy of each arm, mean ± std over seeds. Paper: Steffen et al., "
             "Fig. 5 (mean accuracies over runs on real data)."
             + ("" if paper_set else " Our data is not the paper's, so the two columns answer the same question "
                "on different data; both of the paper's gesture sets are shown."), "",
             "| arm | runs | our train | our val | our test | paper core train | paper core test "
             "| paper extended train | paper extended test |", "|---|---|---|---|---|---|---|---|---|"]
    for arm in map(str, ArmName):
        if arm not in runs:
            continue
        rs = runs[arm]
        tr, va, te = ([r.data.metrics[k] for r in rs if k in r.data.metrics]
                      for k in (TRAIN_ACCURACY, VAL_ACCURACY, TEST_ACCURACY))
        pc, pe = PAPER[("core", arm)], PAPER[("extended", arm)]
        lines.append(f"| {arm} | {len(rs)} | {_mean_std(tr)} | {_mean_std(va)} | {_mean_std(te)} | {_pct(pc[0])} "
                     f"| {_pct(pc[1])} | {_pct(pe[0])} | {_pct(pe[1])} |")
    lines += ["", f"Chance level: {_pct(1 / n_classes) if n_classes else '-'}. "
              f"Paper deployment: {PAPER_DEPLOYMENT}.", "",
              "## Accuracy per epoch (Fig. 5)", "", f"![accuracy per epoch]({f_curves})", "",
              "*Train, validation (where the runs held one out) and test accuracy after each epoch, per arm: "
              "the line is the mean over seeds, the band ± one std (no band with one seed); dashed: chance.*", "",
              "## Best run (Fig. 6a)", "",
              *_best_run_figures(rec, best, out, f"{best.data.tags[ARM_TAG]} arm", chosen_on),
              "## Execution time (Fig. 6b)", "", f"![execution time per sample]({f_lat})", "",
              f"*Wall time to run one {sample_ms:.0f} ms test sample at batch 1 on the training machine with the "
              f"dense float model, per arm (every timed sample of every run); red: real time. The paper's Jetson "
              f"needed 2.02 s per 2 s sample.* The table gives both engines: the dense float model and the "
              f"event-driven exact engine (event and depth arms; the fusion network has no event form).", "",
              *latency_table(rec, runs, sample_ms)]
    lines += ["", "## Runs", "", "| arm | seed | run | epochs | train acc | val acc | test acc "
              "| ms/sample (dense float) | ms/sample (event engine) |", "|---|---|---|---|---|---|---|---|---|"]
    for arm, rs in runs.items():
        for r in rs:
            m = r.data.metrics
            lines.append(f"| {arm} | {r.data.tags.get(SEED_TAG, '0')} | `{r.info.run_id}` | "
                         f"{r.data.params.get('train.epochs', '-')} | {_pct(m.get(TRAIN_ACCURACY))} | "
                         f"{_pct(m.get(VAL_ACCURACY))} | {_pct(m.get(TEST_ACCURACY))} | "
                         f"{m.get(LATENCY_SAMPLE_MS, float('nan')):.1f} | "
                         f"{m.get(LATENCY_EVENT_MS, float('nan')):.1f} |")
    path = out / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------
# Studies
# --------------------------------------------------------------------------------------------


def _storage_url(parent, override: str | None) -> str:
    if override:
        return override
    url = parent.data.params.get("sweep.storage")
    if not url or "***" in url:
        raise SystemExit("the study's storage URL is not recorded in full (it held a password); "
                         "pass --storage URL")
    return url


def study_report(rec: Records, parent, out: Path, command: str, storage: str | None) -> Path:
    import optuna
    from optuna.trial import TrialState

    name = parent.data.tags[STUDY_TAG]
    url = _storage_url(parent, storage)
    study = optuna.load_study(study_name=name, storage=url)
    trials = study.get_trials(deepcopy=False)
    by_number = {t.number: t for t in trials}
    n_obj = len(study.directions)
    metrics = study.metric_names or _recorded_objectives(parent) or [f"objective {i}" for i in range(n_obj)]
    fold_runs: dict[str, list] = {}  # trial number -> its runs, one per subject fold (fold 0 first)
    for r in rec.find(f"tags.`{STUDY_TAG}` = '{name}' and tags.`{KIND_TAG}` = 'trial'", order="ASC"):
        fold_runs.setdefault(r.data.tags.get(TRIAL_TAG), []).append(r)
    for runs_ in fold_runs.values():
        runs_.sort(key=lambda r: int(r.data.tags.get(FOLD_TAG, 0)))
    children = {k: v[0] for k, v in fold_runs.items()}
    confirms = sorted(rec.find(f"tags.`{STUDY_TAG}` = '{name}' and tags.`{KIND_TAG}` = 'confirm' and "
                               "attributes.status = 'FINISHED'", order="ASC"),
                      key=lambda r: (r.data.tags.get(TRIAL_TAG, ""), int(r.data.tags.get(CONFIRM_TAG, 0)),
                                     int(r.data.tags.get(FOLD_TAG, 0))))

    def trained(t):  # a trial that reused an earlier trial's result has no run of its own
        return by_number.get(t.user_attrs.get(DUPLICATE_ATTR), t)

    def test_of(t):  # the mean over the trial's fold runs (each scores every test recording)
        vals = [r.data.metrics[TEST_ACCURACY] for r in fold_runs.get(str(trained(t).number), [])
                if TEST_ACCURACY in r.data.metrics]
        return float(np.mean(vals)) if vals else None

    out.mkdir(parents=True, exist_ok=True)
    figs = {fname: _save(fig, out / fname) for fname, fig in plots.optuna_figures(study, metrics).items()
            if fname != "optimization_history.png"}
    rows = [{"number": t.number, "state": t.state.name.lower(), "baseline": bool(t.user_attrs.get(BASELINE_ATTR)),
             "value": (t.values[0] if t.values else (t.intermediate_values[max(t.intermediate_values)]
                                                     if t.intermediate_values else None))} for t in trials]
    maximize = study.directions[0] == optuna.study.StudyDirection.MAXIMIZE
    figs["optimization_history.png"] = _save(plots.study_history_figure(rows, metrics[0], maximize,
                                                                        f"study {name}"),
                                             out / "optimization_history.png")
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = (study.best_trials if n_obj > 1 else [study.best_trial]) if complete else []
    best = list({trained(t).number: trained(t) for t in best}.values())
    counts = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    wall = [t for t in trials if t.datetime_start and t.datetime_complete]
    ends = [t.datetime_complete for t in wall] + [
        dt.datetime.fromtimestamp(r.info.end_time / 1000) for r in confirms if r.info.end_time]
    span = (max(ends) - min(t.datetime_start for t in wall)) if wall else None
    runs = list(children.values())
    p = parent.data.params

    lines = [f"# Study `{name}`", "",
             f"Written {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC by `{command}` from the Optuna study "
             f"in `{tracking.redact(url)}` and the MLflow records at `{tracking.redact(rec.uri)}` "
             f"(parent run `{parent.info.run_id}`).", "", "Produced by:", "", "```bash",
             parent.data.tags.get(COMMAND_TAG, "(command not recorded)"), "```", "", *_provenance(runs or [parent]),
             f"- arm: {parent.data.tags.get(ARM_TAG, '-')}; objective(s): "
             + ", ".join(f"{m} ({d.name.lower()})" for m, d in zip(metrics, study.directions, strict=True)),
             f"- sampler {p.get('sweep.sampler', '-')}, pruner {p.get('sweep.pruner', '-')} "
             f"(epochs {p.get('sweep.min_epochs', '-')} to {p.get('sweep.max_epochs', '-')} per trial)",
             f"- trials: {len(trials)} ({', '.join(f'{v} {k}' for k, v in counts.items() if v)})"
             + (f"; wall time {span.total_seconds() / 60:.1f} min from the first trial's start to the last "
                "confirmation run's end" if span else ""), ""]

    folds = study.user_attrs.get(FOLDS_ATTR)
    lines += ["## The answer", ""]
    lines += _verdict_lines(parent, confirms, folds)
    lines += [f"Selected on validation ({metrics[0]} of "
              + (f"every training recording, pooled over the subject folds {folds}"
                 if folds else "the validation subjects, drawn from the training part")
              + "); test reported once per run, never used for a choice.", ""]
    base = [t for t in trials if t.user_attrs.get(BASELINE_ATTR) and t.values]
    for t in base:
        lines += [f"- baseline (the default config, trial {t.number}): {metrics[0]} {_pct(t.values[0])}, "
                  f"test/accuracy {_pct(test_of(t))}"]
    for t in best:
        vals = ", ".join(f"{m} {_pct(v) if m.endswith('accuracy') else f'{v:.4g}'}"
                         for m, v in zip(metrics, t.values, strict=True))
        lines += [f"- best trial {t.number}: {vals}, test/accuracy {_pct(test_of(t))}; "
                  + ", ".join(f"`{k}={_param(v)}`" for k, v in t.params.items())]
    if not best:
        lines += ["No trial completed."]
    lines.append("")
    best_yaml = rec.text(parent.info.run_id, BEST_CONFIG_ARTIFACT)
    if best_yaml:
        (out / BEST_CONFIG_ARTIFACT).write_text(best_yaml)
        lines += [f"The recommended config in full is [`{BEST_CONFIG_ARTIFACT}`]({BEST_CONFIG_ARTIFACT}); train it "
                  "(on all training subjects with `data.val_subjects=[]`) with", "", "```bash",
                  f"python -m snnstudy --config-dir {out.as_posix()} --config-name best_config", "```", ""]

    n_imp = len(complete)
    captions = {
        "optimization_history.png": f"{metrics[0]} of every trial: dots completed, crosses pruned (at their "
                                    "last reported epoch), the ring the baseline; the line is the best so far.",
        "param_importances.png": f"Parameter importances for {metrics[0]} (PED-ANOVA over the {n_imp} completed "
                                 "trials; pruned and failed trials are not counted).",
        "pareto_front.png": "Pareto front of the objectives; highlighted points are non-dominated.",
    }
    for fname in ("pareto_front.png", "optimization_history.png", "param_importances.png"):
        if fname in figs:
            lines += [f"![{fname[:-4]}]({fname})", "", f"*{captions[fname]}*", ""]
    if best and str(best[0].number) in children:
        run = children[str(best[0].number)]
        n_classes = int(run.data.tags.get(CLASSES_TAG) or 2)
        curves = {f"{run.data.tags[ARM_TAG]}/{s}": [rec.curve(run.info.run_id, f"{s}/accuracy")]
                  for s in ("train", "val", "test")}
        f = _save(plots.curves_figure(curves, n_classes, f"best trial {best[0].number}"), out / "best_accuracy.png")
        lines += ["## Best trial in detail", "", f"![best trial accuracy per epoch]({f})", "",
                  f"*Train, validation and test accuracy per epoch of trial {best[0].number}; dashed: chance.*", "",
                  *_best_run_figures(rec, run, out, f"trial {best[0].number}")]
        t = rec.latencies(run.info.run_id)
        if t:
            f = _save(plots.latency_figure({run.data.tags[ARM_TAG]: t}, _sample_ms(run)),
                      out / "best_execution_time.png")
            lines += [f"![execution time]({f})", "", f"*Execution time per {_sample_ms(run):.0f} ms test sample "
                      f"of trial {best[0].number} at batch 1 (dense float model); red: real time.*", "",
                      *latency_table(rec, {run.data.tags[ARM_TAG]: [run]}, _sample_ms(run)), ""]
    lines += ["## All trials", "", "Values are the validation objective(s); pruned trials show their last reported "
              "value and epoch. Test accuracy is recorded for every trained run but never read by the study.", "",
              "| trial | state | " + " | ".join(metrics) + " | test/accuracy | params |",
              "|---|---|" + "---|" * n_obj + "---|---|"]
    for t in trials:
        vals = [f"{v:.4g}" for v in t.values] if t.values else ["-"] * n_obj
        if t.state == TrialState.PRUNED and t.intermediate_values:
            step = max(t.intermediate_values)
            vals[0] = f"({t.intermediate_values[step]:.4g} @ epoch {step})"
        params = ", ".join(f"{k}={_param(v)}" for k, v in t.params.items())
        lines.append(f"| {t.number} | {trial_label(t)} | " + " | ".join(vals) + f" | {_pct(test_of(t))} | {params} |")
    path = out / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    return path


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
                   f"{_pct(r.data.metrics.get(VAL_ACCURACY))} | {_pct(r.data.metrics.get(TEST_ACCURACY))} |")
    return [*out, ""]


def _recorded_objectives(parent) -> list[str] | None:
    raw = parent.data.params.get("sweep.objectives", "")
    if not raw.startswith("["):
        return None
    return [o["metric"] for o in json.loads(raw.replace("'", '"'))]


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def _param(v) -> str:
    """A sampled value as people read it: floats to 4 significant digits."""
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def write_report(name: str, tracking_uri: str, out_root: Path, storage: str | None = None,
                 command: str | None = None, folder: str | None = None) -> Path:
    """Write OUT_ROOT/FOLDER/REPORT.md (FOLDER defaults to the study's or pipeline's name)."""
    rec = Records(tracking_uri)
    command = command or f"python -m snnstudy.report {name}"
    kind = KIND_TAG
    pipes = rec.find(f"tags.`{kind}` = 'pipeline' and tags.`{PIPELINE_TAG}` = '{name}'")
    studies = rec.find(f"tags.`{kind}` = 'study' and tags.`{STUDY_TAG}` = '{name}'")
    if not pipes and not studies:
        raise SystemExit(f"no study or pipeline named {name!r} in {tracking.redact(tracking_uri)} "
                         f"(run this where its mlflow.db is, or pass --tracking-uri)")
    newest = max(pipes + studies, key=lambda r: r.info.start_time)
    out = out_root / (folder or name)
    if newest in pipes:
        return pipeline_report(rec, newest, out, command)
    return study_report(rec, newest, out, command, storage)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m snnstudy.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("name", help="a study name (sweep.study_name) or a pipeline name (pipeline.name)")
    ap.add_argument("--tracking-uri", default=f"sqlite:///{Path.cwd()}/mlflow.db",
                    help="MLflow store (default: ./mlflow.db)")
    ap.add_argument("--storage", default=None, help="Optuna storage (default: the URL the study recorded)")
    ap.add_argument("--out", default="sweeps", type=Path, help="reports land in OUT/NAME/ (default: sweeps)")
    ap.add_argument("--folder", default=None, help="the folder under OUT (default: NAME)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    shown = ["python -m snnstudy.report", *(argv if argv is not None else sys.argv[1:])]
    path = write_report(args.name, args.tracking_uri, args.out, args.storage, tracking.redact(" ".join(shown)),
                        args.folder)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
