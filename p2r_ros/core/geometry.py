"""Lifting pixels to 3-D with depth and intrinsics, robust to holes and object edges."""

from __future__ import annotations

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
        depth: ``(H, W) float32`` metres; NaN, inf, 0 or out-of-range values are invalid.
        points: ``(n, 2)`` pixel ``(u, v)``.
        min_depth, max_depth: valid range, metres.
        radius: window radius, pixels.

    Returns:
        ``(n,) float64`` metres, NaN where the window has no valid depth.
    """
    h, w = depth.shape
    pts = np.asarray(points, dtype=np.float64)
    out = np.full(len(pts), np.nan)
    if len(pts) == 0:
        return out
    finite = np.isfinite(pts).all(axis=1)
    u = np.clip(np.rint(np.where(finite, pts[:, 0], 0)).astype(int), 0, w - 1)
    v = np.clip(np.rint(np.where(finite, pts[:, 1], 0)).astype(int), 0, h - 1)
    offs = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offs, offs)
    uu = np.clip(u[:, None] + du.ravel()[None], 0, w - 1)
    vv = np.clip(v[:, None] + dv.ravel()[None], 0, h - 1)
    win = depth[vv, uu].astype(np.float64)
    valid = np.isfinite(win) & (win >= min_depth) & (win <= max_depth)
    win = np.where(valid, win, np.nan)
    has = valid.any(axis=1) & finite
    if has.any():
        out[has] = np.nanpercentile(win[has], 25, axis=1)
    return out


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
    ok = np.isfinite(depth) & (depth >= min_depth) & (depth <= max_depth)
    return float(ok.mean()) if depth.size else 0.0
