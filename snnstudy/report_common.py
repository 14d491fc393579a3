"""What a study's and a pipeline's report share: read access to the MLflow records, the latency
table, and the small formatting and figure helpers of every section."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from snnstudy import plots, tracking
from snnstudy.records import (
    CLASSES_ARTIFACT,
    COMMIT_TAG,
    CONFUSION_CSV,
    DATA_TAG,
    LATENCY_ARTIFACT,
    LATENCY_EVENT_ARTIFACT,
    LATENCY_EVENT_BACKEND_TAG,
    LATENCY_LOAD_TAG,
    LATENCY_THREADS_TAG,
    MACHINE_TAG,
    TEST_ACCURACY,
)

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per figure is noise


def pct(x) -> str:
    """A fraction as a percentage with one decimal; "-" for none."""
    return "-" if x is None else f"{100 * x:.1f}%"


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


def save_figure(fig, path: Path) -> str:
    """Write ``fig`` to ``path`` and close it; returns the file name the report links."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path.name


def provenance_lines(runs) -> list[str]:
    """The data, machines and commits the runs recorded, as bullet lines."""
    def values(tag):
        return sorted({r.data.tags.get(tag, "unknown") for r in runs})

    return [
        f"- data: {', '.join(values(DATA_TAG))}",
        f"- machine: {'; '.join(values(MACHINE_TAG))}",
        f"- commit: {', '.join(values(COMMIT_TAG))}",
    ]


def best_run_figures(rec: Records, run, out: Path, label: str, chosen_on: str = "") -> list[str]:
    """The best run's confusion matrix and its caption (nothing for a run that recorded none)."""
    lines = []
    cm, classes = rec.confusion(run.info.run_id)
    if cm is not None:  # a run without test recordings (a release's training half) scored validation
        split = "test" if TEST_ACCURACY in run.data.metrics else "validation"
        name = save_figure(plots.confusion_figure(cm, classes, f"{label}, {split}"), out / "confusion_best.png")
        lines += [f"![confusion matrix of the best run]({name})", "",
                  f"*Confusion matrix on the {split} split of the best run{chosen_on} ({label}, run "
                  f"`{run.info.run_id}`); counts in the cells, colour = fraction of the true class.*", ""]
    return lines


def sample_ms(run) -> float:
    """The length of one sample in ms, as the run's config recorded it."""
    return float(run.data.params.get("encoding.sample_ms", "nan"))
