"""Classification metrics: Acc@k, per-class accuracy, the confusion matrix
(rows: true class, columns: predicted), and its PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...io import png_figure


def topk_correct(scores: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """(N,) bool: the true class is among the ``k`` highest scores (N, C)
    (ties broken towards the lower class index)."""
    k = min(k, scores.shape[1])
    order = np.argsort(-scores, axis=1, kind="stable")[:, :k]
    return np.any(order == labels[:, None], axis=1)


def classification_metrics(scores: np.ndarray, labels: np.ndarray, class_names: Sequence[str]) -> dict:
    """``acc1``, ``acc5``, ``per_class`` accuracy (None for a class with no
    sample), ``mean_class_acc``, ``confusion`` and ``count``."""
    scores, labels = np.asarray(scores), np.asarray(labels, dtype=np.int64)
    c = len(class_names)
    pred = np.argmax(scores, axis=1) if len(scores) else np.zeros(0, np.int64)
    cm = np.zeros((c, c), np.int64)
    np.add.at(cm, (labels, pred), 1)
    per = {}
    for i, name in enumerate(class_names):
        n = cm[i].sum()
        per[name] = float(cm[i, i] / n) if n else None
    present = [v for v in per.values() if v is not None]
    return {
        "count": int(len(labels)),
        "acc1": float(topk_correct(scores, labels, 1).mean()) if len(labels) else None,
        "acc5": float(topk_correct(scores, labels, 5).mean()) if len(labels) else None,
        "per_class": per,
        "mean_class_acc": float(np.mean(present)) if present else None,
        "confusion": cm.tolist(),
        "class_names": list(class_names),
    }


def confusion_png(path: Path, confusion, class_names: Sequence[str], title: str = "") -> None:
    """The confusion matrix as a PNG (rows normalised; counts written in)."""
    cm = np.asarray(confusion, dtype=np.float64)
    rows = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    n = len(class_names)
    size = max(3.0, 0.45 * n + 1.5)
    with png_figure(path, (size + 1, size)) as (fig, ax):
        im = ax.imshow(rows, vmin=0, vmax=1, cmap="Blues")
        ax.set_xticks(range(n), class_names, rotation=60, ha="right", fontsize=8)
        ax.set_yticks(range(n), class_names, fontsize=8)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        if n <= 25:
            for i in range(n):
                for j in range(n):
                    if cm[i, j]:
                        ax.text(
                            j,
                            i,
                            int(cm[i, j]),
                            ha="center",
                            va="center",
                            fontsize=7,
                            color="w" if rows[i, j] > 0.5 else "k",
                        )
        fig.colorbar(im, ax=ax, fraction=0.046)
        ax.set_title(title, fontsize=9)
