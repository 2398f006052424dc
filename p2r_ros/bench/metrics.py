"""Metrics of reward quality: average precision, Spearman correlation, the success-failure gap."""

from __future__ import annotations

import numpy as np


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve of ``scores`` ranking positives (``labels`` True) first.

    The step-wise definition (as scikit-learn's ``average_precision_score``): the mean over
    positives of the precision at their rank; tied scores are taken as one threshold.
    NaN when there is no positive or no negative.
    """
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels, bool)
    if y.all() or not y.any():
        return float('nan')
    order = np.argsort(-s, kind='mergesort')
    s, y = s[order], y[order]
    distinct = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each threshold
    tp = np.cumsum(y)[distinct]
    fp = (distinct + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / y.sum()
    prev_recall = np.r_[0.0, recall[:-1]]
    return float(np.sum((recall - prev_recall) * precision))


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties); NaN for fewer than 3 pairs or a constant."""
    from scipy.stats import spearmanr

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.ptp(a[ok]) == 0 or np.ptp(b[ok]) == 0:
        return float('nan')
    return float(spearmanr(a[ok], b[ok]).statistic)


def resample(values: np.ndarray, n: int = 50) -> np.ndarray:
    """Values over normalized time [0, 1], linearly interpolated to ``n`` points."""
    v = np.asarray(values, np.float64)
    if len(v) == 1:
        return np.full(n, v[0])
    return np.interp(np.linspace(0, 1, n), np.linspace(0, 1, len(v)), v)


def success_gap(curves: list[np.ndarray], success: np.ndarray, n: int = 50) -> np.ndarray | None:
    """Mean success curve minus mean failure curve over normalized time, in units of the curves' std."""
    success = np.asarray(success, bool)
    if success.all() or not success.any():
        return None
    r = np.stack([resample(c, n) for c in curves])
    scale = float(np.nanstd(r)) or 1.0
    return (np.nanmean(r[success], axis=0) - np.nanmean(r[~success], axis=0)) / scale
