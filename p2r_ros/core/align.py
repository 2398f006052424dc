"""Aligning rollout points to demo points (paper Sec. 3.2).

The transform maps the rollout's first-frame points onto the demo's first-frame points and is
then applied to every later rollout frame. Fits are robust: RANSAC on minimal samples, then a
least-squares refit on the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from p2r_ros.errors import ConfigError, InputError


@dataclass
class Alignment:
    """``x -> scale * R @ x + t`` applied to rollout points.

    Attributes:
        kind: ``none``, ``translation2d`` or ``similarity3d``.
        R: ``(d, d)`` rotation.
        t: ``(d,)`` translation (pixels for 2-D, metres for 3-D).
        scale: uniform scale.
        inliers: ``(n,) bool`` correspondences consistent with the fit.
    """

    kind: str
    R: np.ndarray
    t: np.ndarray
    scale: float = 1.0
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``(n, d)`` rollout points to the demo frame."""
        return self.scale * points @ self.R.T + self.t

    def as_dict(self) -> dict[str, Any]:
        return {'kind': self.kind, 'R': self.R.tolist(), 't': self.t.tolist(), 'scale': float(self.scale),
                'inliers': int(self.inliers.sum()), 'points': int(len(self.inliers))}


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True,
            weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Args:
        src, dst: ``(n, d)`` corresponding points, n >= d.
        weights: ``(n,)`` non-negative weights, or None.

    Returns:
        ``(R (d, d), t (d,), s)``.
    """
    n, d = src.shape
    wts = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    wts = wts / wts.sum()
    mu_s = wts @ src
    mu_d = wts @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * wts[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[-1, -1] = -1
    R = U @ D @ Vt
    var_s = float((wts * (xs ** 2).sum(axis=1)).sum())
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 1e-12 else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def fit_similarity3d(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    threshold: float,
    confidence: np.ndarray | None = None,
    iterations: int = 200,
    seed: int = 0,
) -> Alignment:
    """Robust 3-D similarity from rollout ``src`` to demo ``dst`` (``(n, 3)`` metres).

    RANSAC over 3-point samples (drawn in proportion to match confidence), scored by the
    number of correspondences within ``threshold`` metres, then Umeyama on the inliers.
    Rows with NaN are ignored. With fewer than 3 usable rows it falls back to a translation.
    """
    n = len(src)
    ok = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1)
    inliers = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        msg = 'no matched point has valid depth in both the demo and the rollout first frame; check depth'
        raise InputError(msg)
    if len(idx) < 3:
        t = np.median(dst[idx] - src[idx], axis=0)
        inliers[idx] = True
        return Alignment('similarity3d', np.eye(3), t, 1.0, inliers)
    s_, d_ = src[idx], dst[idx]
    c = np.ones(len(idx)) if confidence is None else np.clip(np.asarray(confidence, np.float64)[idx], 1e-3, None)
    # Weighted sampling without replacement, all samples at once (Gumbel top-k).
    keys = np.log(c / c.sum()) + np.random.default_rng(seed).gumbel(size=(iterations, len(idx)))
    samples = np.argpartition(-keys, 2, axis=1)[:, :3]
    best = _best_hypothesis(s_, d_, samples, threshold)
    best_count = -1 if best is None else int(best.sum())
    if best is None or best_count < 3:
        t = np.median(d_ - s_, axis=0)
        inliers[idx] = True
        return Alignment('similarity3d', np.eye(3), t, 1.0, inliers)
    R, t, s = umeyama(s_[best], d_[best])
    # One refinement round with the refit's own inliers.
    err = np.linalg.norm(s * s_ @ R.T + t - d_, axis=1)
    refined = err < threshold
    if refined.sum() >= 3:
        R, t, s = umeyama(s_[refined], d_[refined])
        best = refined
    inliers[idx[best]] = True
    return Alignment('similarity3d', R, t, s, inliers)


def _umeyama_batch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`umeyama` (unweighted) on a stack of samples ``(m, k, d)``: ``(R (m,d,d), t (m,d), s (m,))``."""
    mu_s, mu_d = src.mean(axis=1), dst.mean(axis=1)
    xs, xd = src - mu_s[:, None], dst - mu_d[:, None]
    k, d = src.shape[1], src.shape[2]
    cov = np.einsum('mki,mkj->mij', xd, xs) / k
    U, S, Vt = np.linalg.svd(cov)
    sign = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    D = np.ones((len(src), d))
    D[:, -1] = sign
    R = U @ (D[:, :, None] * Vt)
    var_s = (xs ** 2).sum(axis=(1, 2)) / k
    s = np.where(var_s > 1e-12, (S * D).sum(axis=1) / np.maximum(var_s, 1e-300), 1.0)
    t = mu_d - s[:, None] * np.einsum('mij,mj->mi', R, mu_s)
    return R, t, s


def _best_hypothesis(src: np.ndarray, dst: np.ndarray, samples: np.ndarray, threshold: float) -> np.ndarray | None:
    """The inlier mask of the best RANSAC hypothesis over ``samples`` (``(m, 3)`` row indices).

    Best = most inliers, then the lowest mean inlier error, then the earliest sample; samples
    that are collinear or whose scale is outside (0.2, 5) are skipped. None when all are.
    """
    a = src[samples]
    area = np.linalg.norm(np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), axis=1)
    R, t, s = _umeyama_batch(a, dst[samples])
    ok = (area >= 1e-9) & (s > 0.2) & (s < 5.0)
    if not ok.any():
        return None
    R, t, s = R[ok], t[ok], s[ok]
    pred = s[:, None, None] * np.einsum('nj,mij->mni', src, R) + t[:, None]
    err = np.linalg.norm(pred - dst[None], axis=2)
    inl = err < threshold
    count = inl.sum(axis=1)
    with np.errstate(invalid='ignore', divide='ignore'):
        mean_err = np.where(count > 0, (err * inl).sum(axis=1) / count, np.inf)
    top = np.flatnonzero(count == count.max())
    return inl[top[np.argmin(mean_err[top])]]


def fit_translation2d(src: np.ndarray, dst: np.ndarray, *, threshold: float) -> Alignment:
    """Robust 2-D translation from rollout ``src`` to demo ``dst`` (``(n, 2)`` pixels).

    The median displacement, then the mean displacement over the points within ``threshold``
    pixels of it.
    """
    ok = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1)
    if not ok.any():
        msg = 'no finite matched points to align; check the demo and the rollout first frame'
        raise InputError(msg)
    disp = dst - src
    t = np.median(disp[ok], axis=0)
    inliers = ok & (np.linalg.norm(disp - t, axis=1) < threshold)
    if inliers.any():
        t = disp[inliers].mean(axis=0)
    else:
        inliers = ok
    return Alignment('translation2d', np.eye(2), t, 1.0, inliers)


#: The alignments by name; ``auto`` resolves to one of the others (:func:`resolve_alignment`).
ALIGNMENTS = ('auto', 'none', 'translation2d', 'similarity3d')


def identity(dims: int, n: int) -> Alignment:
    """The ``none`` alignment."""
    return Alignment('none', np.eye(dims), np.zeros(dims), 1.0, np.ones(n, dtype=bool))


def resolve_alignment(name: str, dims: int) -> str:
    """Turn ``auto`` into a concrete alignment for points of ``dims`` dimensions, and check the pair."""
    if name == 'auto':
        return 'similarity3d' if dims == 3 else 'translation2d'
    if name == 'similarity3d' and dims != 3:
        msg = 'alignment similarity3d needs 3-D points (depth and camera_info in demo and rollout); ' \
              'use translation2d or auto'
        raise ConfigError(msg)
    if name == 'translation2d' and dims != 2:
        msg = 'alignment translation2d works on 2-D points; set point_dims to 2d or use auto/similarity3d'
        raise ConfigError(msg)
    return name


def fit_alignment(name: str, src: np.ndarray, dst: np.ndarray, *, config: Any,
                  confidence: np.ndarray | None = None) -> Alignment:
    """Fit the alignment called ``name`` (already resolved) from rollout ``src`` to demo ``dst``."""
    dims = src.shape[1]
    if name == 'none':
        return identity(dims, len(src))
    if name == 'translation2d':
        return fit_translation2d(src, dst, threshold=config.ransac_threshold_px)
    if name == 'similarity3d':
        return fit_similarity3d(src, dst, threshold=config.ransac_threshold_m, confidence=confidence)
    msg = f'unknown alignment {name!r}'
    raise ConfigError(msg)
