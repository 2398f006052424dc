"""Lifting pixels to 3-D with depth and intrinsics, robust to holes and object edges."""

from __future__ import annotations

import functools

import numpy as np


def sample_depth(
    depth: np.ndarray,
    points: np.ndarray,
    *,
    min_depth: float,
    max_depth: float,
    radius: int = 2,
) -> np.ndarray:
    """Depth at sub-pixel points, robust to NaN/zero holes and depth edges.

    Takes the valid depths in a ``(2r+1)^2`` window around each point and returns their 25th
    percentile: a hole at the centre is filled from its neighbours, and at an object's edge the
    nearer surface (the tracked object, not the background behind it) wins.

    Args:
        depth: ``(H, W) float32`` metres; NaN, inf, 0 (no return) and out-of-range values are invalid.
        points: ``(n, 2)`` pixel ``(u, v)``.
        min_depth, max_depth: valid range, metres.
        radius: window radius, pixels.

    Returns:
        ``(n,) float64`` metres, NaN where the window has no valid depth.
    """
    h, w = depth.shape
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if n == 0:
        return np.full(0, np.nan)
    # A few whole-array operations per frame: this runs for every frame of every episode, and at
    # tens of points numpy's per-call overhead, not the arithmetic, is what costs.
    finite = np.isfinite(pts).all(axis=1)
    top = (w - 1, h - 1)
    centre = np.minimum(np.maximum(np.rint(np.where(finite[:, None], pts, 0.0)).astype(np.intp), 0), top)
    uv = np.minimum(np.maximum(centre[:, None, :] + _window_offsets(radius), 0), top)
    win = np.take(depth, uv[..., 1] * w + uv[..., 0]).astype(np.float64)
    valid = (win > 0) & (win >= min_depth) & (win <= max_depth)  # False for NaN and inf too
    counts = valid.sum(axis=1)
    # 25th percentile of each window's valid values, interpolated linearly like np.percentile.
    srt = np.sort(np.where(valid, win, _NO_DEPTH), axis=1)
    last = np.maximum(counts - 1, 0)
    pos = 0.25 * last
    lo = pos.astype(np.intp)
    rows = np.arange(n)
    z = srt[rows, lo]
    z = z + (srt[rows, np.minimum(lo + 1, last)] - z) * (pos - lo)
    return np.where((counts > 0) & finite, z, np.nan)


_NO_DEPTH = 1e30  # sorts after every valid depth; never read for a window with a valid value


@functools.lru_cache(maxsize=8)
def _window_offsets(radius: int) -> np.ndarray:
    """``(1, (2r+1)^2, 2)`` ``(du, dv)`` offsets of a square window, row-major."""
    offs = np.arange(-radius, radius + 1)
    return np.stack([np.tile(offs, len(offs)), np.repeat(offs, len(offs))], axis=1)[None]


def unproject(points: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels plus depth to camera-frame 3-D points.

    Args:
        points: ``(n, 2)`` pixel ``(u, v)``.
        z: ``(n,)`` metres along the optical axis (NaN allowed).
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(n, 3) float64`` metres (x right, y down, z forward); NaN rows where ``z`` is NaN.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x = (points[:, 0] - cx) * z / fx
    y = (points[:, 1] - cy) * z / fy
    return np.stack([x, y, z], axis=1)


def lift_points(
    depth: np.ndarray,
    K: np.ndarray,
    points: np.ndarray,
    *,
    min_depth: float,
    max_depth: float,
) -> np.ndarray:
    """``(n, 2)`` pixels to ``(n, 3)`` metres with :func:`sample_depth`; NaN rows where depth is missing."""
    z = sample_depth(depth, points, min_depth=min_depth, max_depth=max_depth)
    return unproject(np.asarray(points, dtype=np.float64), z, K)


def valid_depth_fraction(depth: np.ndarray, *, min_depth: float, max_depth: float) -> float:
    """Fraction of pixels of ``depth`` that hold a usable value."""
    ok = (depth > 0) & (depth >= min_depth) & (depth <= max_depth)  # NaN, inf and 0 (no return) are not
    return float(ok.mean()) if depth.size else 0.0
