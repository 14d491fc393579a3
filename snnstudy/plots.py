"""Figures people would rather look at than read: learning curves and confusion matrices."""

from __future__ import annotations

import matplotlib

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
    """Train/test accuracy and loss per epoch, with the chance level."""
    epochs = [h["epoch"] for h in history]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    for split, style in (("train", "-o"), ("test", "-s")):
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
