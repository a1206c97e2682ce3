"""Classification metrics of the paper's Table II (numpy only).

Gate and stop: accuracy, precision, recall, F1 with class 1 (corrective / stop) positive.
Corrector: accuracy and macro precision, recall, F1 over the classes present in the targets
or the predictions (a class neither predicted nor present does not count).
"""
from __future__ import annotations

import numpy as np


def confusion(y_true: np.ndarray, y_pred: np.ndarray, num_classes: int) -> np.ndarray:
    """``[num_classes, num_classes]`` counts, rows = truth, columns = prediction."""
    m = np.zeros((num_classes, num_classes), dtype=np.int64)
    np.add.at(m, (np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)), 1)
    return m


def binary_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """accuracy / precision / recall / f1 with 1 the positive class (0 where undefined)."""
    t, p = np.asarray(y_true).astype(bool), np.asarray(y_pred).astype(bool)
    tp, fp, fn = int((t & p).sum()), int((~t & p).sum()), int((t & ~p).sum())
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"accuracy": float((t == p).mean()) if t.size else 0.0, "precision": prec, "recall": rec,
            "f1": f1, "n": int(t.size), "positives": int(t.sum())}


def macro_metrics(y_true: np.ndarray, y_pred: np.ndarray, num_classes: int) -> dict[str, float]:
    """accuracy and macro precision / recall / F1 over the classes that occur."""
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    m = confusion(y_true, y_pred, num_classes)
    present = (m.sum(0) + m.sum(1)) > 0
    tp = np.diag(m).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = np.where(m.sum(0) > 0, tp / m.sum(0), 0.0)
        rec = np.where(m.sum(1) > 0, tp / m.sum(1), 0.0)
        f1 = np.where(prec + rec > 0, 2 * prec * rec / (prec + rec), 0.0)
    k = max(int(present.sum()), 1)
    return {"accuracy": float((y_true == y_pred).mean()) if y_true.size else 0.0,
            "precision": float(prec[present].sum() / k), "recall": float(rec[present].sum() / k),
            "f1": float(f1[present].sum() / k), "n": int(y_true.size)}


def copycat_rate(prev_action: np.ndarray, pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """How often the model repeats the previous action vs how often the expert does.

    Only steps with a real previous action (``prev_action`` in 0..11) count. A copycat model
    (Wen et al. 2020) repeats far more often than the expert and is right mostly when the
    expert repeats too.
    """
    prev, pred, target = (np.asarray(a) for a in (prev_action, pred, target))
    ok = (prev >= 0) & (prev < 12)
    if not ok.any():
        return {"n": 0, "model_repeats": 0.0, "expert_repeats": 0.0, "acc_when_expert_changes": 0.0}
    prev, pred, target = prev[ok], pred[ok], target[ok]
    change = target != prev
    return {"n": int(ok.sum()), "model_repeats": float((pred == prev).mean()),
            "expert_repeats": float((target == prev).mean()),
            "acc_when_expert_changes": float((pred[change] == target[change]).mean()) if change.any() else 0.0}
