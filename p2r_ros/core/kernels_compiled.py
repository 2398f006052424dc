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

from p2r_ros.core import kernels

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


@nb.njit(**_JIT)
def _surface(depth: np.ndarray, hide: np.ndarray, K: np.ndarray, u: int, v: int, min_depth: float,
             max_depth: float, out: np.ndarray) -> bool:
    """The surface point and normal at pixel ``(u, v)`` into ``out[:3]`` and ``out[3:]``, each NaN where
    :func:`p2r_ros.core.kernels.surface_at` gives NaN (the normal needs the four neighbours' depths, not the
    pixel's own); True where both are valid."""
    h, w = depth.shape
    out[:] = np.nan
    if u < 1 or u >= w - 1 or v < 1 or v >= h - 1:
        return False
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    zc = np.float64(depth[v, u])
    ok = zc >= min_depth and zc <= max_depth and zc > 0
    if ok and hide.shape[0] > 0 and hide[v, u]:
        ok = False
    if ok:
        out[0], out[1], out[2] = (u - cx) * zc / fx, (v - cy) * zc / fy, zc
    q = np.empty((4, 3))
    for j in range(4):
        du = 1 if j == 0 else (-1 if j == 1 else 0)
        dv = 1 if j == 2 else (-1 if j == 3 else 0)
        uu, vv = u + du, v + dv
        z = np.float64(depth[vv, uu])
        if not (z >= min_depth and z <= max_depth and z > 0) or (hide.shape[0] > 0 and hide[vv, uu]):
            return False  # the normal needs all four
        q[j, 0], q[j, 1], q[j, 2] = (uu - cx) * z / fx, (vv - cy) * z / fy, z
    a0, a1, a2 = q[0, 0] - q[1, 0], q[0, 1] - q[1, 1], q[0, 2] - q[1, 2]
    b0, b1, b2 = q[2, 0] - q[3, 0], q[2, 1] - q[3, 1], q[2, 2] - q[3, 2]
    n0, n1, n2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if not norm > 0:
        return False
    n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
    if n0 * out[0] + n1 * out[1] + n2 * out[2] > 0:  # towards the camera (False where the point is NaN)
        n0, n1, n2 = -n0, -n1, -n2
    out[3], out[4], out[5] = n0, n1, n2
    return ok


@nb.njit(**_JIT)
def surface_at(depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, min_depth: float, max_depth: float,
               hide: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`p2r_ros.core.kernels.surface_at` as one loop."""
    n = u.shape[0]
    P = np.full((n, 3), np.nan)
    N = np.full((n, 3), np.nan)
    out = np.empty(6)
    for i in range(n):
        _surface(depth, hide, K, int(u[i]), int(v[i]), min_depth, max_depth, out)
        P[i] = out[:3]
        N[i] = out[3:]
    return P, N


#: :func:`p2r_ros.core.kernels.rotation`, compiled (the same statements).
rotation = nb.njit(**_JIT)(kernels.rotation)


@nb.njit(**_JIT)
def icp_fit(X0: np.ndarray, N0: np.ndarray, depth: np.ndarray, hide: np.ndarray, K: np.ndarray, R: np.ndarray,
            t: np.ndarray, min_depth: float, max_depth: float, ref_trace: float, tolerances: np.ndarray,
            min_cosine: float, min_pairs: int, damping: float, damping_floor: float,
            max_rotation: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """:func:`p2r_ros.core.kernels.icp_fit` as loops (the normal equations summed point by point)."""
    iterations = tolerances.shape[0]
    n = X0.shape[0]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R = R.copy()
    t = t.copy()
    out = np.empty(6)
    J = np.empty(6)
    A = np.empty((6, 6))
    b = np.empty(6)
    for it in range(iterations + 1):
        tol = tolerances[min(it, iterations - 1)]
        A[:] = 0.0
        b[:] = 0.0
        pairs = 0
        through = 0
        for i in range(n):
            x0 = R[0, 0] * X0[i, 0] + R[0, 1] * X0[i, 1] + R[0, 2] * X0[i, 2] + t[0]
            x1 = R[1, 0] * X0[i, 0] + R[1, 1] * X0[i, 1] + R[1, 2] * X0[i, 2] + t[1]
            x2 = R[2, 0] * X0[i, 0] + R[2, 1] * X0[i, 1] + R[2, 2] * X0[i, 2] + t[2]
            if not x2 > 0:
                continue
            u = fx * x0 / x2 + cx
            v = fy * x1 / x2 + cy
            if not (abs(u) < 1e6 and abs(v) < 1e6):
                continue
            if not _surface(depth, hide, K, int(np.rint(u)), int(np.rint(v)), min_depth, max_depth, out):
                continue
            m0 = R[0, 0] * N0[i, 0] + R[0, 1] * N0[i, 1] + R[0, 2] * N0[i, 2]
            m1 = R[1, 0] * N0[i, 0] + R[1, 1] * N0[i, 1] + R[1, 2] * N0[i, 2]
            m2 = R[2, 0] * N0[i, 0] + R[2, 1] * N0[i, 1] + R[2, 2] * N0[i, 2]
            dz = out[2] - x2
            pair = abs(dz) < tol and out[3] * m0 + out[4] * m1 + out[5] * m2 > min_cosine
            if it == iterations:
                pairs += pair
                through += m0 * x0 + m1 * x1 + m2 * x2 < 0 and dz > tol
                continue
            if not pair:
                continue
            pairs += 1
            n0, n1, n2 = out[3], out[4], out[5]
            r = (x0 - out[0]) * n0 + (x1 - out[1]) * n1 + (x2 - out[2]) * n2
            J[0], J[1], J[2] = x1 * n2 - x2 * n1, x2 * n0 - x0 * n2, x0 * n1 - x1 * n0
            J[3], J[4], J[5] = n0, n1, n2
            wgt = 1.0 / max(1.0, abs(r) / (tol / 4))  # Huber
            for a in range(6):
                b[a] += J[a] * wgt * r
                for c in range(a, 6):  # the upper triangle; mirrored below
                    A[a, c] += J[a] * J[c] * wgt
        if it == iterations:
            return R, t, float(pairs - through), ref_trace
        if pairs < min_pairs:
            return R, t, -math.inf, ref_trace
        tr = 0.0
        for a in range(6):
            tr += A[a, a]
            for c in range(a):
                A[a, c] = A[c, a]
        if math.isnan(ref_trace):
            ref_trace = tr
        lam = damping * max(tr, damping_floor * ref_trace) / 6 + 1e-12
        for a in range(6):
            A[a, a] += lam
        xi = -np.linalg.solve(A, b)
        if not np.isfinite(xi).all() or math.sqrt(xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]) > max_rotation:
            return R, t, -math.inf, ref_trace
        dR = rotation(xi[:3])
        R = dR @ R
        t = dR @ t + xi[3:]
    return R, t, -math.inf, ref_trace  # not reached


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
    X0 = np.array([[0.0, 0.0, 1.0]])
    N0 = np.array([[0.0, 0.0, -1.0]])
    u = np.array([1], np.intp)
    tol = np.array([0.1, 0.02])
    for d in (depth, view):
        for hide in (np.zeros((0, 0), np.bool_), np.zeros(d.shape, np.bool_)):
            surface_at(d, K, u, u, 0.0, 10.0, hide)
            icp_fit(X0, N0, d, hide, K, np.eye(3), np.zeros(3), 0.0, 10.0, np.nan, tol, 0.7, 10, 0.01, 0.3, 0.5)
