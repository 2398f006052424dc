"""Lifting pixels to 3-D with depth and intrinsics, robust to holes and object edges."""

from __future__ import annotations

from typing import Any

import numpy as np

from p2r_ros.core import kernels

#: Radius of the depth window each point's depth is taken from (a 5x5 window).
DEPTH_WINDOW_PX = 2


def sample_depth(
    depth: np.ndarray,
    points: np.ndarray,
    *,
    min_depth: float,
    max_depth: float,
    radius: int = DEPTH_WINDOW_PX,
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
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.full(0, np.nan)
    return kernels.sample_depth(np.asarray(depth), pts, float(min_depth), float(max_depth), int(radius))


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


def project_points(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(n, 3)`` camera-frame metres to ``(n, 2)`` pixels (NaN rows for points at or behind the camera)."""
    X = np.asarray(X, np.float64)
    z = X[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        uv = np.stack([K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2]], axis=1)
    uv[~(z > 0)] = np.nan
    return uv


def lift_points(
    depth: np.ndarray,
    K: np.ndarray,
    points: np.ndarray,
    *,
    min_depth: float,
    max_depth: float,
    hold: np.ndarray | None = None,
) -> np.ndarray:
    """``(n, 2)`` pixels to ``(n, 3)`` metres with :func:`sample_depth` and :func:`unproject` (one compiled
    loop); rows where depth is missing are NaN, or the rows of ``hold`` (``(n, 3)``) when given."""
    pts = np.asarray(points)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    keep = _NO_HOLD if hold is None else np.asarray(hold, dtype=np.float64)
    return kernels.lift(np.asarray(depth), np.asarray(K, dtype=np.float64), pts, float(min_depth),
                        float(max_depth), DEPTH_WINDOW_PX, keep)


_NO_HOLD = np.zeros((0, 3))


def depth_tolerance(config: Any, depth: float | np.ndarray) -> float | np.ndarray:
    """How far apart two depths may lie and still be one surface: ``depth_tolerance_m`` plus
    ``depth_tolerance_fraction`` of ``depth`` (metres; a scalar or an array, as ``depth``)."""
    return config.depth_tolerance_m + config.depth_tolerance_fraction * depth


def valid_depth_fraction(depth: np.ndarray, *, min_depth: float, max_depth: float) -> float:
    """Fraction of pixels of ``depth`` that hold a usable value."""
    ok = (depth > 0) & (depth >= min_depth) & (depth <= max_depth)  # NaN, inf and 0 (no return) are not
    return float(ok.mean()) if depth.size else 0.0


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions ``(x, y, z, w)`` (ROS order) to ``(..., 3, 3)`` rotation matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def fill_nan_over_time(x: np.ndarray) -> np.ndarray:
    """Forward- then backward-fill NaN rows of ``(H, n, d)`` along time, per point."""
    out = x.copy()
    H = out.shape[0]
    for t in range(1, H):
        bad = ~np.isfinite(out[t]).all(axis=1)
        out[t][bad] = out[t - 1][bad]
    for t in range(H - 2, -1, -1):
        bad = ~np.isfinite(out[t]).all(axis=1)
        out[t][bad] = out[t + 1][bad]
    return out
