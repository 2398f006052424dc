"""Metrics of reward quality: average precision, Spearman correlation, the success-failure gap."""

from __future__ import annotations

import numpy as np

from p2r_ros.core.reward import spearman  # noqa: F401  (the benches' Spearman is the core's, which VOC uses too)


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


#: TAP-Vid's distance thresholds, pixels at 256x256 (Doersch et al. 2022).
TAPVID_THRESHOLDS_PX = (1, 2, 4, 8, 16)
TAPVID_SIZE = 256


def tapvid_metrics(pred: np.ndarray, pred_visible: np.ndarray, true: np.ndarray, true_visible: np.ndarray,
                   size: tuple[int, int]) -> dict[str, float]:
    """TAP-Vid's point-tracking metrics of one video, queried on its first frame.

    Coordinates are scaled from ``size`` ``(height, width)`` to 256x256 first; the query frame (0)
    is not evaluated, nor are points that are not visible in it.

    Args:
        pred: ``(T, n, 2)`` predicted pixels; pred_visible: ``(T, n) bool``.
        true: ``(T, n, 2)`` true pixels (NaN allowed where not visible); true_visible: ``(T, n) bool``.

    Returns:
        ``delta_avg`` (the share of visible points within each threshold, averaged over the thresholds),
        ``occlusion_accuracy`` (the share of points whose visibility is predicted right),
        ``average_jaccard`` (TP / (TP + FP + FN) at each threshold, averaged), and ``points``, the
        number of points evaluated. NaN metrics when there is nothing to evaluate.
    """
    pred = np.asarray(pred, np.float64)
    true = np.asarray(true, np.float64)
    tv = np.asarray(true_visible, bool)
    pv = np.asarray(pred_visible, bool)
    queried = tv[0]
    out = {'delta_avg': float('nan'), 'occlusion_accuracy': float('nan'), 'average_jaccard': float('nan'),
           'points': int(queried.sum())}
    if pred.shape[0] < 2 or not queried.any():
        return out
    scale = np.array([TAPVID_SIZE / size[1], TAPVID_SIZE / size[0]])
    p, t = pred[1:, queried] * scale, true[1:, queried] * scale
    tv, pv = tv[1:, queried], pv[1:, queried]
    with np.errstate(invalid='ignore'):
        dist = np.linalg.norm(p - t, axis=-1)
    dist[~np.isfinite(dist)] = np.inf
    out['occlusion_accuracy'] = float(np.mean(pv == tv))
    within, jaccard = [], []
    for thr in TAPVID_THRESHOLDS_PX:
        close = dist < thr
        if tv.any():
            within.append(float((close & tv).sum() / tv.sum()))
        tp = (close & tv & pv).sum()
        fp = (pv & ~(close & tv)).sum()
        denom = tv.sum() + fp
        jaccard.append(float(tp / denom) if denom else float('nan'))
    out['delta_avg'] = float(np.mean(within)) if within else float('nan')
    out['average_jaccard'] = float(np.nanmean(jaccard)) if np.isfinite(jaccard).any() else float('nan')
    return out
