"""The report's table and figures, from the MLflow records of the validation steps alone.

    python sweeps/utd_depth/figures.py [--uri sqlite:///mlflow.db] [--experiment utd_depth_dev]
        [--final RUN_NAME]

Prints one markdown row per run (best and last validation accuracy, epochs, wall time) and writes
``validation_curve.png`` (train / validation accuracy per epoch of the final run, beside the
baseline) and ``confusion_val.png`` (the final run's confusion matrix on the validation subject,
which the run logged as confusion_matrix.csv since no test subject was there).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from snnstudy import plots
from snnstudy.tracking import client

HERE = Path(__file__).resolve().parent


def _history(c, run_id: str) -> list[dict]:
    rows: dict[int, dict] = {}
    for key in ("train/accuracy", "train/loss", "val/accuracy", "val/loss"):
        for m in c.get_metric_history(run_id, key):
            rows.setdefault(m.step, {"epoch": m.step})[key] = m.value
    return [rows[k] for k in sorted(rows)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--uri", default=f"sqlite:///{HERE.parents[1] / 'mlflow.db'}")
    ap.add_argument("--experiment", default="utd_depth_dev")
    ap.add_argument("--final", default=None, help="run name of the final recipe's run")
    ap.add_argument("--baseline", default="baseline_default")
    args = ap.parse_args()
    c = client(args.uri)
    exp = c.get_experiment_by_name(args.experiment)
    runs = c.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])
    by_name = {}
    print("| run | epochs | last val | mean val, last 5 epochs | best val (epoch) | last train | wall |")
    print("|---|---|---|---|---|---|---|")
    for r in runs:
        if r.info.status != "FINISHED":
            continue
        h = _history(c, r.info.run_id)
        if not h or "val/accuracy" not in h[-1]:
            continue
        by_name[r.info.run_name] = (r, h)
        wall = (r.info.end_time - r.info.start_time) / 60e3
        val = [x["val/accuracy"] for x in h]
        best = int(np.argmax(val))
        print(f"| {r.info.run_name} | {len(h)} | {100 * val[-1]:.1f}% | {100 * np.mean(val[-5:]):.1f}% "
              f"| {100 * val[best]:.1f}% ({best + 1}) | {100 * h[-1]['train/accuracy']:.1f}% | {wall:.1f} min |")
    if args.final is None:
        return
    run, hist = by_name[args.final]
    fig = plots.accuracy_figure(hist, 27, "UTD-MHAD depth recipe: train subjects 1, 3, 5; validation subject 7")
    if args.baseline in by_name:
        base = by_name[args.baseline][1]
        fig.axes[0].plot([x["epoch"] for x in base], [x["val/accuracy"] for x in base], ":", color="gray",
                         label="val, default depth arm")
        fig.axes[0].legend(fontsize=8)
    fig.savefig(HERE / "validation_curve.png", dpi=120)
    local = Path(c.download_artifacts(run.info.run_id, "confusion_matrix.csv"))
    cm = np.array([[int(v) for v in line.split(",")] for line in local.read_text().splitlines()])
    classes = Path(c.download_artifacts(run.info.run_id, "classes.txt")).read_text().splitlines()
    plots.confusion_figure(cm, classes, "validation subject 7").savefig(HERE / "confusion_val.png", dpi=120)
    print(f"wrote {HERE / 'validation_curve.png'} and {HERE / 'confusion_val.png'}")


if __name__ == "__main__":
    main()
