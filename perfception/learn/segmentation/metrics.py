"""Segmentation metrics from a confusion matrix.

Rows are ground truth, columns predictions; voxels labelled
:data:`~perfception.geometry.classes.IGNORE_LABEL` are left out. Per class:
IoU = TP / (TP + FP + FN) and accuracy = TP / (TP + FN). mIoU and mAcc
average over the classes *present in the ground truth* (TP + FN > 0), the
rule of the ScanNet benchmark scripts; a class never seen in the ground
truth is reported with ``null`` values and does not count.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...geometry.classes import IGNORE_LABEL


def confusion(pred: np.ndarray, gt: np.ndarray, num_classes: int, ignore: int = IGNORE_LABEL) -> np.ndarray:
    """(C, C) int64 counts of (ground truth, prediction) pairs."""
    pred = np.asarray(pred).ravel()
    gt = np.asarray(gt).ravel()
    ok = gt != ignore
    g, p = gt[ok].astype(np.int64), pred[ok].astype(np.int64)
    if len(g) and (g.max() >= num_classes or g.min() < 0):
        raise ValueError(f"ground-truth labels outside 0..{num_classes - 1}")
    p = np.clip(p, 0, num_classes - 1)
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def scores(cm: np.ndarray, class_names: Sequence[str]) -> dict:
    """``miou``, ``macc``, ``overall_acc``, ``per_class`` and the classes present."""
    cm = np.asarray(cm, dtype=np.float64)
    tp = np.diag(cm)
    gt = cm.sum(1)
    pr = cm.sum(0)
    present = gt > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = tp / (gt + pr - tp)
        acc = tp / gt
    per_class = {
        name: {
            "iou": float(iou[i]) if present[i] else None,
            "acc": float(acc[i]) if present[i] else None,
            "gt_voxels": int(gt[i]),
            "predicted_voxels": int(pr[i]),
        }
        for i, name in enumerate(class_names)
    }
    return {
        "miou": float(np.mean(iou[present])) if present.any() else None,
        "macc": float(np.mean(acc[present])) if present.any() else None,
        "overall_acc": float(tp.sum() / cm.sum()) if cm.sum() else None,
        "classes_present": [n for n, p in zip(class_names, present) if p],
        "per_class": per_class,
        "rule": "means over classes present in the ground truth; ignored voxels excluded",
    }
