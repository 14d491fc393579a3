"""Figures people would rather look at than read: learning curves and confusion matrices."""

from __future__ import annotations

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def confusion_matrix(y_true, y_pred, n_classes: int) -> np.ndarray:
    cm = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(cm, (np.asarray(y_true, int), np.asarray(y_pred, int)), 1)
    return cm


def confusion_figure(cm: np.ndarray, classes: list[str], title: str = "confusion matrix (test)"):
    n = len(classes)
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * n, 0.8 + 0.5 * n))
    rows = cm.sum(axis=1, keepdims=True)
    frac = np.divide(cm, rows, out=np.zeros(cm.shape, float), where=rows > 0)
    im = ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    for i in range(n):
        for j in range(n):
            if cm[i, j]:
                ax.text(j, i, str(cm[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if frac[i, j] > 0.5 else "black")
    ax.set_xticks(range(n), classes, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(n), classes, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    acc = np.trace(cm) / max(cm.sum(), 1)
    ax.set_title(f"{title}: accuracy {acc:.1%}", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, label="fraction of true class")
    fig.tight_layout()
    return fig


def accuracy_figure(history: list[dict], n_classes: int, title: str = ""):
    """Train/val/test accuracy and loss per epoch (the splits the history has), with the chance level."""
    epochs = [h["epoch"] for h in history]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    for split, style in (("train", "-o"), ("val", "-^"), ("test", "-s")):
        if not history or f"{split}/accuracy" not in history[0]:
            continue
        a1.plot(epochs, [h[f"{split}/accuracy"] for h in history], style, ms=3, label=split)
        a2.plot(epochs, [h[f"{split}/loss"] for h in history], style, ms=3, label=split)
    a1.axhline(1 / n_classes, color="gray", ls="--", lw=1, label="chance")
    a1.set_ylim(0, 1)
    a1.set_xlabel("epoch")
    a1.set_ylabel("accuracy")
    a2.set_xlabel("epoch")
    a2.set_ylabel("SpikeRate loss per sample")
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def curves_figure(curves: dict[str, list[list[float]]], n_classes: int, title: str = ""):
    """Mean +- std over runs of accuracy per epoch, one line per arm, train (val) and test side by
    side (the paper's Fig. 5). ``curves["event/train"]`` is a list of per-run accuracy lists."""
    splits = [s for s in ("train", "val", "test") if any(k.endswith(f"/{s}") and r and r[0] for k, r in curves.items())]
    fig, axes = plt.subplots(1, len(splits), figsize=(5 * len(splits), 3.6), sharey=True, squeeze=False)
    axes = axes[0]
    colors = {"event": "C0", "depth": "C1", "fusion": "C2"}
    for ax, split in zip(axes, splits, strict=True):
        for key, runs in sorted(curves.items()):
            arm, s = key.split("/")
            if s != split or not runs:
                continue
            n = min(len(r) for r in runs)
            a = np.asarray([r[:n] for r in runs], float)
            x = np.arange(1, n + 1)
            mean, std = a.mean(0), a.std(0)
            ax.plot(x, mean, color=colors.get(arm), label=f"{arm} (n={len(runs)})")
            if len(runs) > 1:
                ax.fill_between(x, mean - std, mean + std, color=colors.get(arm), alpha=0.2, lw=0)
        ax.axhline(1 / n_classes, color="gray", ls="--", lw=1, label="chance")
        ax.set_ylim(0, 1)
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.set_title(f"{split} accuracy", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (mean ± std over runs)")
    axes[1].legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def latency_figure(times_ms: dict[str, list[float]], sample_ms: float, title: str = ""):
    """Distribution of execution time per sample, per arm, against the real-time line (Fig. 6b)."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    arms = [a for a, t in times_ms.items() if len(t)]
    data = [np.asarray(times_ms[a], float) for a in arms]
    hi = max([sample_ms, *[d.max() for d in data]]) * 1.1
    bins = np.linspace(0, hi, 50)
    for a, d in zip(arms, data, strict=True):
        ax.hist(d, bins=bins, alpha=0.6, label=f"{a}: mean {d.mean():.1f} ms (n={d.size})")
    ax.axvline(sample_ms, color="red", ls="--", lw=1.2, label=f"real time ({sample_ms:.0f} ms of data)")
    ax.set_xlabel("execution time per sample (ms, batch 1)")
    ax.set_ylabel("samples")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def optuna_figures(study, names: list[str]) -> dict:
    """The study's optimisation history, parameter importances and (two objectives) Pareto front.
    A figure Optuna cannot draw for this study (too few trials, one parameter) is left out."""
    import contextlib
    import warnings

    import optuna
    from optuna.visualization import matplotlib as ovm

    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)

    figures = {}
    first = None if len(names) == 1 else (lambda t: t.values[0])
    with contextlib.suppress(Exception):
        figures["optimization_history.png"] = ovm.plot_optimization_history(study, target=first,
                                                                             target_name=names[0])
    if len(names) > 1:
        with contextlib.suppress(Exception):
            figures["pareto_front.png"] = ovm.plot_pareto_front(study, target_names=names)
    with contextlib.suppress(Exception):
        evaluator = optuna.importance.PedAnovaImportanceEvaluator()
        figures["param_importances.png"] = ovm.plot_param_importances(study, evaluator=evaluator, target=first,
                                                                      target_name=names[0])
    out = {}
    for fname, ax in figures.items():
        fig = ax.figure if hasattr(ax, "figure") else np.asarray(ax).flat[0].figure
        fig.set_size_inches(8, 4.5)
        fig.tight_layout()
        out[fname] = fig
    return out


def study_history_figure(rows: list[dict], metric: str, maximize: bool = True, title: str = ""):
    """Every trial's objective by trial number: completed trials as dots, pruned ones as crosses at
    their last reported value, the baseline ringed, the best completed so far as a step line.
    ``rows``: dicts with number, value, state (complete | pruned | fail), baseline."""
    fig, ax = plt.subplots(figsize=(8, 4))
    done = [r for r in rows if r["value"] is not None and r["state"] in ("complete", "pruned")]
    for state, marker, label in (("complete", "o", "complete"), ("pruned", "x", "pruned (last value)")):
        pts = [r for r in done if r["state"] == state]
        if pts:
            ax.scatter([r["number"] for r in pts], [r["value"] for r in pts], marker=marker, s=28,
                       color="C0" if state == "complete" else "C3", label=f"{label} (n={len(pts)})")
    base = [r for r in done if r.get("baseline")]
    if base:
        ax.scatter([r["number"] for r in base], [r["value"] for r in base], s=160, facecolors="none",
                   edgecolors="k", label="baseline (default config)")
    best, xs, ys = None, [], []
    for r in sorted(done, key=lambda r: r["number"]):
        if r["state"] == "complete" and (best is None or (r["value"] > best if maximize else r["value"] < best)):
            best = r["value"]
        if best is not None:
            xs.append(r["number"])
            ys.append(best)
    if xs:
        ax.step(xs, ys, where="post", color="C2", label="best completed so far")
    ax.set_xlabel("trial")
    ax.set_ylabel(metric)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
