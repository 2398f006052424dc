"""The per-frame kernels of :mod:`p2r_ros.core.kernels` as loops compiled with numba.

Each piece is one loop, so that tens of points cost no numpy per-call overhead (about 15 us a frame
against 110 us for the numpy statements). The functions are compiled on first use and cached on disk
(``cache=True``); :func:`warm_up` compiles or loads them all ahead of time, so that no episode start
waits for the compiler. Only :func:`p2r_ros.core.kernels.use_compiled` imports this module: numba and
LLVM cost a process about 120 MB.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True)


@nb.njit(**_JIT)
def sample_depth(depth: np.ndarray, points: np.ndarray, min_depth: float, max_depth: float,
                 radius: int) -> np.ndarray:
    """25th percentile of the valid depths in a ``(2r+1)^2`` window at each point (NaN where none)."""
    h, w = depth.shape
    n = points.shape[0]
    out = np.full(n, np.nan)
    side = 2 * radius + 1
    buf = np.empty(side * side)
    for i in range(n):
        u, v = points[i, 0], points[i, 1]
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        cu = min(max(int(np.rint(u)), 0), w - 1)
        cv = min(max(int(np.rint(v)), 0), h - 1)
        cnt = 0
        for dv in range(-radius, radius + 1):
            y = min(max(cv + dv, 0), h - 1)
            for du in range(-radius, radius + 1):
                x = min(max(cu + du, 0), w - 1)
                z = np.float64(depth[y, x])
                if z > 0 and z >= min_depth and z <= max_depth:  # False for NaN and inf too
                    q = cnt  # insertion into the sorted buffer (at most 25 values: no allocation)
                    while q > 0 and buf[q - 1] > z:
                        buf[q] = buf[q - 1]
                        q -= 1
                    buf[q] = z
                    cnt += 1
        if cnt == 0:
            continue
        last = cnt - 1
        pos = 0.25 * last
        lo = int(pos)
        z0 = buf[lo]
        out[i] = z0 + (buf[min(lo + 1, last)] - z0) * (pos - lo)  # linear, as np.percentile
    return out


@nb.njit(**_JIT)
def lift(depth: np.ndarray, K: np.ndarray, points: np.ndarray, min_depth: float, max_depth: float,
         radius: int, hold: np.ndarray) -> np.ndarray:
    """``(n, 3)`` camera-frame points; rows without depth are NaN, or ``hold``'s rows when it has n rows."""
    z = sample_depth(depth, points, min_depth, max_depth, radius)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = points.shape[0]
    out = np.empty((n, 3))
    use_hold = hold.shape[0] == n
    for i in range(n):
        u, v = np.float64(points[i, 0]), np.float64(points[i, 1])
        x = (u - cx) * z[i] / fx
        y = (v - cy) * z[i] / fy
        if use_hold and not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z[i])):
            out[i, 0], out[i, 1], out[i, 2] = hold[i, 0], hold[i, 1], hold[i, 2]
        else:
            out[i, 0], out[i, 1], out[i, 2] = x, y, z[i]
    return out


@nb.njit(**_JIT)
def window(points: np.ndarray, margin: int, scale: int, w: int, h: int) -> tuple[int, int, int, int]:
    """Bounding box of the finite points grown by ``margin``, its corner on a multiple of ``scale``."""
    lo_x = lo_y = np.inf
    hi_x = hi_y = -np.inf
    for i in range(points.shape[0]):
        u, v = points[i, 0], points[i, 1]
        if math.isfinite(u) and math.isfinite(v):
            lo_x, lo_y = min(lo_x, u), min(lo_y, v)
            hi_x, hi_y = max(hi_x, u), max(hi_y, v)
    if lo_x == np.inf:
        return 0, 0, w, h
    x0 = max(0, int(math.floor(lo_x)) - margin) // scale * scale
    y0 = max(0, int(math.floor(lo_y)) - margin) // scale * scale
    x1 = min(w, int(math.ceil(hi_x)) + margin + 1)
    y1 = min(h, int(math.ceil(hi_y)) + margin + 1)
    return x0, y0, x1, y1


@nb.njit(**_JIT)
def lk_verdict(prev: np.ndarray, p1: np.ndarray, p0r: np.ndarray, st1: np.ndarray, st2: np.ndarray,
               x0: int, y0: int, w: int, h: int, fb_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward positions in the full frame and which points pass the forward-backward and bounds checks."""
    n = prev.shape[0]
    new = np.empty((n, 2), np.float32)
    visible = np.zeros(n, np.bool_)
    ox, oy = np.float32(x0), np.float32(y0)
    top_x, top_y = np.float32(w - 1), np.float32(h - 1)
    thr = np.float32(fb_threshold)
    for i in range(n):
        nx, ny = p1[i, 0, 0] + ox, p1[i, 0, 1] + oy
        new[i, 0], new[i, 1] = nx, ny
        dx, dy = p0r[i, 0, 0] + ox - prev[i, 0], p0r[i, 0, 1] + oy - prev[i, 1]
        fb = np.float32(math.sqrt(dx * dx + dy * dy))
        inside = nx >= 0 and ny >= 0 and nx <= top_x and ny <= top_y  # False for NaN
        visible[i] = st1[i, 0] != 0 and st2[i, 0] != 0 and fb < thr and inside
    return new, visible


@nb.njit(**_JIT)
def hide_drifted(visible: np.ndarray, idx: np.ndarray, ref: np.ndarray, ref_norm: np.ndarray,
                 patches: np.ndarray, threshold: float) -> None:
    """Mark ``visible[idx[j]]`` False where patch ``j`` correlates below ``threshold`` with its reference.

    ``ref``: ``(n, k)`` mean-free reference patches and ``ref_norm`` their norms; ``patches``: ``(m, s, s)``
    for the points ``idx``. Two flat patches correlate 1.
    """
    k = patches.shape[1] * patches.shape[2]
    for j in range(idx.shape[0]):
        i = idx[j]
        p = patches[j].ravel()
        mean = 0.0
        for t in range(k):
            mean += p[t]
        mean /= k
        dot = 0.0
        nb2 = 0.0
        for t in range(k):
            c = p[t] - mean
            dot += ref[i, t] * c
            nb2 += c * c
        norm = math.sqrt(nb2)
        if ref_norm[i] < 1e-3 and norm < 1e-3:
            continue  # both flat
        if dot / max(ref_norm[i] * norm, 1e-6) < threshold:
            visible[i] = False


def warm_up() -> None:
    """Compile (or load from the on-disk cache) every kernel for the types the pipeline uses."""
    pts = np.array([[1.0, 1.0], [2.0, 2.0]], np.float32)
    depth = np.ones((4, 4), np.float32)
    view = depth.copy()
    view.flags.writeable = False  # the node's 32FC1 depth is a read-only view of the message: its own type
    K = np.eye(3)
    for d in (depth, view):
        sample_depth(d, pts.astype(np.float64), 0.0, 10.0, 1)
        lift(d, K, pts, 0.0, 10.0, 1, np.zeros((0, 3)))
        lift(d, K, pts.astype(np.float64), 0.0, 10.0, 1, np.zeros((0, 3)))
    window(pts, 4, 2, 4, 4)
    st = np.ones((2, 1), np.uint8)
    new, vis = lk_verdict(pts, pts.reshape(-1, 1, 2), pts.reshape(-1, 1, 2), st, st, 0, 0, 4, 4, 1.0)
    ref = np.zeros((2, 9), np.float32)
    hide_drifted(vis, np.array([0, 1], np.int64), ref, np.zeros(2, np.float32), np.zeros((2, 3, 3), np.float32), 0.5)
