"""A pipeline's REPORT.md: its arms' runs beside the paper's figures (Fig. 5, 6a and 6b), one
helper per report section."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np

from snnstudy import plots, tracking
from snnstudy.records import (
    ARM_TAG,
    CLASSES_ARTIFACT,
    CLASSES_TAG,
    COMMAND_TAG,
    LATENCY_EVENT_MS,
    LATENCY_SAMPLE_MS,
    PIPELINE_TAG,
    SEED_TAG,
    TEST_ACCURACY,
    TRAIN_ACCURACY,
    VAL_ACCURACY,
    VAL_LOSS,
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
from snnstudy.schema import ArmName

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


def _mean_std(vals) -> str:
    if not vals:
        return "-"
    a = np.asarray(vals, float)
    return f"{100 * a.mean():.1f} ± {100 * a.std(ddof=1):.1f}%" if a.size > 1 else f"{100 * a[0]:.1f}%"


def pipeline_report(rec: Records, parent, out: Path, command: str) -> Path:
    """Write OUT/REPORT.md and its figures for the pipeline of run ``parent``."""
    name = parent.data.tags[PIPELINE_TAG]
    runs = _arm_runs(rec, parent, name)
    all_runs = [r for rs in runs.values() for r in rs]
    n_classes = int(all_runs[0].data.tags.get(CLASSES_TAG) or 0) or len(
        (rec.text(all_runs[0].info.run_id, CLASSES_ARTIFACT) or "x").split())
    vocab = all_runs[0].data.params.get("data.vocabulary", "")
    curves = {}
    for arm, rs in runs.items():
        for split in ("train", "val", "test"):
            curves[f"{arm}/{split}"] = [rec.curve(r.info.run_id, f"{split}/accuracy") for r in rs]
    out.mkdir(parents=True, exist_ok=True)
    f_curves = save_figure(plots.curves_figure(curves, n_classes, f"pipeline {name}: accuracy per epoch"),
                           out / "accuracy_per_epoch.png")
    best, chosen_on = _best_run(all_runs)
    times = {arm: [t for r in rs for t in rec.latencies(r.info.run_id)] for arm, rs in runs.items()}
    ms = sample_ms(best)
    f_lat = save_figure(plots.latency_figure(times, ms, "execution time per sample"), out / "execution_time.png")
    lines = [*_header(rec, parent, name, command, all_runs, n_classes),
             *_paper_table(runs, n_classes, vocab if vocab in ("core", "extended") else None),
             *_figure_sections(rec, runs, best, chosen_on, out, f_curves, f_lat, ms),
             *_runs_table(runs)]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _arm_runs(rec: Records, parent, name: str) -> dict[str, list]:
    """The newest finished run per (arm, seed), by arm in the arms' order; none is an error."""
    children = rec.find(tracking.child_filter(parent.info.run_id), order="ASC")
    runs: dict[str, dict[str, object]] = {str(a): {} for a in ArmName}
    for r in children:
        runs.setdefault(r.data.tags[ARM_TAG], {})[r.data.tags.get(SEED_TAG, "0")] = r
    runs = {a: list(rs.values()) for a, rs in runs.items() if rs}
    if not runs:
        raise SystemExit(f"pipeline {name!r} (run {parent.info.run_id}) has no finished arm runs yet")
    return runs


def _best_run(all_runs: list) -> tuple[object, str]:
    """The best run and how it was chosen: on validation (the test split only scores it), ties
    broken by the lower validation loss; without validation, on test."""
    if all(VAL_ACCURACY in r.data.metrics for r in all_runs):
        best = max(all_runs, key=lambda r: (r.data.metrics[VAL_ACCURACY], -r.data.metrics.get(VAL_LOSS, 0.0)))
        return best, " (highest final validation accuracy)"
    best = max(all_runs, key=lambda r: r.data.metrics.get(TEST_ACCURACY, -1))
    return best, " (highest final test accuracy: not every run held a validation split out)"


def _header(rec: Records, parent, name: str, command: str, all_runs: list, n_classes: int) -> list[str]:
    """Title, where the report comes from, the producing command and what the runs saw."""
    vocab = all_runs[0].data.params.get("data.vocabulary", "")
    data_name = all_runs[0].data.params.get("data.name", "")
    return [f"# Pipeline `{name}`", "",
            f"Written {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC by `{command}` from the MLflow "
            f"records at `{tracking.redact(rec.uri)}` (pipeline run `{parent.info.run_id}`).", "",
            "Produced by:", "", "```bash", parent.data.tags.get(COMMAND_TAG, "(command not recorded)"), "```",
            "", *provenance_lines(all_runs), f"- seeds: {sorted({r.data.tags.get(SEED_TAG, '0') for r in all_runs})}",
            f"- classes: {n_classes} ({data_name}{', ' + vocab if vocab else ''})", ""]


def _paper_table(runs: dict[str, list], n_classes: int, paper_set: str | None) -> list[str]:
    """Each arm's final accuracies (mean ± std over seeds) beside the paper's Fig. 5 figures."""
    lines = ["## Accuracy beside the paper's", "",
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
        lines.append(f"| {arm} | {len(rs)} | {_mean_std(tr)} | {_mean_std(va)} | {_mean_std(te)} | {pct(pc[0])} "
                     f"| {pct(pc[1])} | {pct(pe[0])} | {pct(pe[1])} |")
    return [*lines, "", f"Chance level: {pct(1 / n_classes) if n_classes else '-'}. "
            f"Paper deployment: {PAPER_DEPLOYMENT}.", ""]


def _figure_sections(rec: Records, runs: dict[str, list], best, chosen_on: str, out: Path, f_curves: str,
                     f_lat: str, ms: float) -> list[str]:
    """Fig. 5 (accuracy per epoch), Fig. 6a (the best run's confusion matrix) and Fig. 6b
    (execution time, with both engines' latency table)."""
    return ["## Accuracy per epoch (Fig. 5)", "", f"![accuracy per epoch]({f_curves})", "",
            "*Train, validation (where the runs held one out) and test accuracy after each epoch, per arm: "
            "the line is the mean over seeds, the band ± one std (no band with one seed); dashed: chance.*", "",
            "## Best run (Fig. 6a)", "",
            *best_run_figures(rec, best, out, f"{best.data.tags[ARM_TAG]} arm", chosen_on),
            "## Execution time (Fig. 6b)", "", f"![execution time per sample]({f_lat})", "",
            f"*Wall time to run one {ms:.0f} ms test sample at batch 1 on the training machine with the "
            f"dense float model, per arm (every timed sample of every run); red: real time. The paper's Jetson "
            f"needed 2.02 s per 2 s sample.* The table gives both engines: the dense float model and the "
            f"event-driven exact engine (event and depth arms; the fusion network has no event form).", "",
            *latency_table(rec, runs, ms)]


def _runs_table(runs: dict[str, list]) -> list[str]:
    """One row per run: its seed, id, epochs, final accuracies and both engines' latency."""
    lines = ["", "## Runs", "", "| arm | seed | run | epochs | train acc | val acc | test acc "
             "| ms/sample (dense float) | ms/sample (event engine) |", "|---|---|---|---|---|---|---|---|---|"]
    for arm, rs in runs.items():
        for r in rs:
            m = r.data.metrics
            lines.append(f"| {arm} | {r.data.tags.get(SEED_TAG, '0')} | `{r.info.run_id}` | "
                         f"{r.data.params.get('train.epochs', '-')} | {pct(m.get(TRAIN_ACCURACY))} | "
                         f"{pct(m.get(VAL_ACCURACY))} | {pct(m.get(TEST_ACCURACY))} | "
                         f"{m.get(LATENCY_SAMPLE_MS, float('nan')):.1f} | "
                         f"{m.get(LATENCY_EVENT_MS, float('nan')):.1f} |")
    return lines

