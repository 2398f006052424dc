"""The per-frame kernels of tracking and lifting: depth sampling, lifting, the Lucas-Kanade window, its
forward-backward verdict and the drift check; and the object tracker's surface sampling and ICP fit.

Two implementations give the same results (``test/test_kernels.py`` checks each against the other): numpy
statements here, the default, and the same work as numba loops (:mod:`p2r_ros.core.kernels_compiled`), which
:func:`use_compiled` switches to. They agree bit for bit, except the fit, whose normal equations the loop sums
in another order (to 1e-9). For the point tracker the loops save about 0.1 ms a frame, which counts when a
rescoring worker scores thousands of frames a second, and cost a process about 120 MB (numba and LLVM), which
counts on a robot's computer. So offline scoring (:func:`score_episode <p2r_ros.rescore.score_episode>`, the
benches) compiles them, and the live node keeps numpy: at 30 Hz, 0.1 ms is 0.3 % of a frame. The object
tracker's fit (``object_tracker: icp``) is another matter, about 60 ms a frame with numpy at 640x480 and about
10 compiled, so a scorer that uses it compiles the kernels as it warms up
(:meth:`p2r_ros.core.episode.EpisodeScorer.warm_up`), in the node too.

Callers use the documented wrappers in :mod:`p2r_ros.core.geometry`, :mod:`p2r_ros.core.track` and
:mod:`p2r_ros.core.objtrack`, which call these through the module (``kernels.lift(...)``), so that
:func:`use_compiled` reaches them.
"""

from __future__ import annotations

import functools
import math
import sys
import types

import numpy as np

_NO_DEPTH = 1e30  # sorts after every valid depth (max_depth_m <= 1000); never read for a window with one
_NAMES = ('sample_depth', 'lift', 'window', 'lk_verdict', 'hide_drifted', 'surface_at', 'icp_fit')


@functools.lru_cache(maxsize=8)
def _window_offsets(radius: int) -> np.ndarray:
    """``(1, (2r+1)^2, 2)`` ``(du, dv)`` offsets of a square window, row-major."""
    offs = np.arange(-radius, radius + 1)
    return np.stack([np.tile(offs, len(offs)), np.repeat(offs, len(offs))], axis=1)[None]


def sample_depth(depth: np.ndarray, points: np.ndarray, min_depth: float, max_depth: float,
                 radius: int) -> np.ndarray:
    """25th percentile of the valid depths in a ``(2r+1)^2`` window at each point (NaN where none)."""
    h, w = depth.shape
    n = len(points)
    finite = np.isfinite(points).all(axis=1)
    top = (w - 1, h - 1)
    centre = np.minimum(np.maximum(np.rint(np.where(finite[:, None], points, 0.0)).astype(np.intp), 0), top)
    uv = np.minimum(np.maximum(centre[:, None, :] + _window_offsets(radius), 0), top)
    win = np.take(depth, uv[..., 1] * w + uv[..., 0]).astype(np.float64)
    valid = (win > 0) & (win >= min_depth) & (win <= max_depth)  # False for NaN and inf too
    counts = valid.sum(axis=1)
    # Interpolated linearly, as np.percentile.
    srt = np.sort(np.where(valid, win, _NO_DEPTH), axis=1)
    last = np.maximum(counts - 1, 0)
    pos = 0.25 * last
    lo = pos.astype(np.intp)
    rows = np.arange(n)
    z = srt[rows, lo]
    z = z + (srt[rows, np.minimum(lo + 1, last)] - z) * (pos - lo)
    return np.where((counts > 0) & finite, z, np.nan)


def lift(depth: np.ndarray, K: np.ndarray, points: np.ndarray, min_depth: float, max_depth: float,
         radius: int, hold: np.ndarray) -> np.ndarray:
    """``(n, 3)`` camera-frame points; rows without depth are NaN, or ``hold``'s rows when it has n rows."""
    z = sample_depth(depth, points, min_depth, max_depth, radius)
    pts = points.astype(np.float64)
    out = np.empty((len(pts), 3))
    out[:, 0] = (pts[:, 0] - K[0, 2]) * z / K[0, 0]
    out[:, 1] = (pts[:, 1] - K[1, 2]) * z / K[1, 1]
    out[:, 2] = z
    if hold.shape[0] == len(pts):
        bad = ~np.isfinite(out).all(axis=1)
        out[bad] = hold[bad]
    return out


def window(points: np.ndarray, margin: int, scale: int, w: int, h: int) -> tuple[int, int, int, int]:
    """Bounding box of the finite points grown by ``margin``, its corner on a multiple of ``scale``."""
    if len(points) == 0:
        return 0, 0, w, h
    lo, hi = points.min(axis=0), points.max(axis=0)  # NaN or inf where any point is not finite
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        points = points[np.isfinite(points).all(axis=1)]
        if len(points) == 0:
            return 0, 0, w, h
        lo, hi = points.min(axis=0), points.max(axis=0)
    lo_x, lo_y = lo.tolist()
    hi_x, hi_y = hi.tolist()
    x0 = max(0, math.floor(lo_x) - margin) // scale * scale
    y0 = max(0, math.floor(lo_y) - margin) // scale * scale
    return x0, y0, min(w, math.ceil(hi_x) + margin + 1), min(h, math.ceil(hi_y) + margin + 1)


def lk_verdict(prev: np.ndarray, p1: np.ndarray, p0r: np.ndarray, st1: np.ndarray, st2: np.ndarray,
               x0: int, y0: int, w: int, h: int, fb_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward positions in the full frame and which points pass the forward-backward and bounds checks."""
    off = np.array([x0, y0], np.float32)
    new = p1.reshape(-1, 2) + off
    d = p0r.reshape(-1, 2) + off - prev
    fb = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    inside = (new[:, 0] >= 0) & (new[:, 1] >= 0) & (new[:, 0] <= np.float32(w - 1)) & (new[:, 1] <= np.float32(h - 1))
    visible = (st1[:, 0] != 0) & (st2[:, 0] != 0) & (fb < np.float32(fb_threshold)) & inside  # NaN: False
    return new, visible


def hide_drifted(visible: np.ndarray, idx: np.ndarray, ref: np.ndarray, ref_norm: np.ndarray,
                 patches: np.ndarray, threshold: float) -> None:
    """Mark ``visible[idx[j]]`` False where patch ``j`` correlates below ``threshold`` with its reference.

    ``ref``: ``(n, k)`` mean-free reference patches and ``ref_norm`` their norms; ``patches``: ``(m, s, s)``
    for the points ``idx``. Two flat patches correlate 1.
    """
    # Sums in order along each row (cumsum), as the loop adds them: numpy's pairwise .sum() rounds otherwise.
    p = patches.reshape(len(patches), -1).astype(np.float64)
    c = p - (np.cumsum(p, axis=1)[:, -1] / p.shape[1])[:, None]
    norm = np.sqrt(np.cumsum(c * c, axis=1)[:, -1])
    rn = ref_norm[idx].astype(np.float64)
    ncc = np.cumsum(ref[idx] * c, axis=1)[:, -1] / np.maximum(rn * norm, 1e-6)
    flat = (rn < 1e-3) & (norm < 1e-3)
    visible[idx[~flat & (ncc < threshold)]] = False


def surface_at(depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, min_depth: float, max_depth: float,
               hide: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The surface at integer pixels ``(u, v)``: ``(n, 3)`` camera-frame points and unit normals towards the
    camera (from the four neighbours' depth); NaN where one of the five depths is invalid or on ``hide`` (an
    ``(H, W)`` bool mask, or ``(0, 0)`` for none), or at the image's border."""
    h, w = depth.shape[:2]
    inside = (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
    uc, vc = np.clip(u, 1, w - 2), np.clip(v, 1, h - 2)

    def point(du: int, dv: int) -> np.ndarray:
        uu, vv = uc + du, vc + dv
        z = np.asarray(depth[vv, uu], np.float64)
        with np.errstate(invalid='ignore'):
            ok = (z >= min_depth) & (z <= max_depth) & (z > 0)  # False for NaN and inf too
        if hide.shape[0]:
            ok &= ~hide[vv, uu]
        z = np.where(ok & inside, z, np.nan)
        return np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], axis=1)

    P = point(0, 0)
    a, b = point(1, 0) - point(-1, 0), point(0, 1) - point(0, -1)
    N = np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                  a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)
    with np.errstate(invalid='ignore', divide='ignore'):
        N /= np.sqrt(N[:, 0] * N[:, 0] + N[:, 1] * N[:, 1] + N[:, 2] * N[:, 2])[:, None]
        N[N[:, 0] * P[:, 0] + N[:, 1] * P[:, 1] + N[:, 2] * P[:, 2] > 0] *= -1  # towards the camera
    return P, N


def rotation(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of axis-angle ``w`` (Rodrigues' formula; the identity below 1e-12 rad)."""
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    c, s = math.cos(theta), math.sin(theta)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return c * np.eye(3) + (1.0 - c) * np.outer(k, k) + s * cross


def icp_fit(X0: np.ndarray, N0: np.ndarray, depth: np.ndarray, hide: np.ndarray, K: np.ndarray, R: np.ndarray,
            t: np.ndarray, min_depth: float, max_depth: float, ref_trace: float, tolerances: np.ndarray,
            min_cosine: float, min_pairs: int, damping: float, damping_floor: float,
            max_rotation: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """One coarse-to-fine point-to-plane fit of a model (``X0`` points, ``N0`` normals) to ``depth`` from pose
    ``(R, t)``, with projective association: ``(R, t, score, ref_trace)``.

    Iteration ``i`` pairs a model point with the surface at its pixel where their depths agree within
    ``tolerances[i]`` and their normals to ``min_cosine``, and takes one damped, Huber-weighted Gauss-Newton
    step. The score (after the last step) is the pairs less the model points the camera sees through (something
    farther, facing it); -inf where a step had fewer than ``min_pairs`` pairs or diverged (a rotation step over
    ``max_rotation``). ``ref_trace``: the normal equations' trace of the object's first fit (NaN: this is it),
    which floors the damping at ``damping_floor`` of it; returned, set where it was NaN.
    """
    iterations = len(tolerances)
    for it in range(iterations + 1):
        tol = tolerances[min(it, iterations - 1)]
        Xp = X0 @ R.T + t
        Np = N0 @ R.T
        with np.errstate(divide='ignore', invalid='ignore'):
            u = K[0, 0] * Xp[:, 0] / Xp[:, 2] + K[0, 2]
            v = K[1, 1] * Xp[:, 1] / Xp[:, 2] + K[1, 2]
            bad = ~(Xp[:, 2] > 0) | ~(np.abs(u) < 1e6) | ~(np.abs(v) < 1e6)  # behind, NaN or far off: no pixel
        ui = np.where(bad, -1, np.rint(np.where(bad, 0.0, u))).astype(np.intp)
        vi = np.where(bad, -1, np.rint(np.where(bad, 0.0, v))).astype(np.intp)
        Y, n = numpy_kernels.surface_at(depth, K, ui, vi, min_depth, max_depth, hide)  # numpy's, compiled or not
        fin = ~np.isnan(Y[:, 2]) & ~np.isnan(n[:, 0])
        with np.errstate(invalid='ignore'):
            dz = Y[:, 2] - Xp[:, 2]
            cosine = n[:, 0] * Np[:, 0] + n[:, 1] * Np[:, 1] + n[:, 2] * Np[:, 2]
            pair = fin & (np.abs(dz) < tol) & (cosine > min_cosine)
            if it == iterations:
                facing = Np[:, 0] * Xp[:, 0] + Np[:, 1] * Xp[:, 1] + Np[:, 2] * Xp[:, 2] < 0
                through = fin & facing & (dz > tol)
                return R, t, float(pair.sum() - through.sum()), ref_trace
        if pair.sum() < min_pairs:
            return R, t, -math.inf, ref_trace
        Xo, no, Yo = Xp[pair], n[pair], Y[pair]
        r = (Xo[:, 0] - Yo[:, 0]) * no[:, 0] + (Xo[:, 1] - Yo[:, 1]) * no[:, 1] + (Xo[:, 2] - Yo[:, 2]) * no[:, 2]
        J = np.stack([Xo[:, 1] * no[:, 2] - Xo[:, 2] * no[:, 1], Xo[:, 2] * no[:, 0] - Xo[:, 0] * no[:, 2],
                      Xo[:, 0] * no[:, 1] - Xo[:, 1] * no[:, 0], no[:, 0], no[:, 1], no[:, 2]], axis=1)
        wgt = 1.0 / np.maximum(1.0, np.abs(r) / (tol / 4))  # Huber
        A = J.T @ (J * wgt[:, None])
        b = J.T @ (wgt * r)
        tr = float(np.trace(A))
        if math.isnan(ref_trace):
            ref_trace = tr
        A += (damping * max(tr, damping_floor * ref_trace) / 6 + 1e-12) * np.eye(6)
        xi = -np.linalg.solve(A, b)
        if not np.isfinite(xi).all() or math.sqrt(xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2]) > max_rotation:
            return R, t, -math.inf, ref_trace
        dR = rotation(xi[:3])
        R, t = dR @ R, dR @ t + xi[3:]
    return R, t, -math.inf, ref_trace  # not reached


#: The numpy statements, whichever this module's names point to (:func:`use_compiled` rebinds those).
numpy_kernels = types.SimpleNamespace(**{name: globals()[name] for name in _NAMES})


def use_compiled() -> bool:
    """Switch this process to the numba loops (loaded from their on-disk cache, or compiled once); True if
    they are in use. Without numba the numpy statements stay (the same results)."""
    module = sys.modules[__name__]
    if getattr(module, '_compiled', None) is not None:
        return True
    try:
        from p2r_ros.core import kernels_compiled
    except ImportError:
        return False
    kernels_compiled.warm_up()
    for name in _NAMES:
        setattr(module, name, getattr(kernels_compiled, name))
    module._compiled = kernels_compiled
    return True


def offline_process() -> None:
    """Set up a process that scores offline (a rescoring worker, a benchmark's): OpenCV on one thread, as the node
    runs it, and the compiled loops (:func:`use_compiled`)."""
    from p2r_ros.core import cvthreads

    cvthreads.single_threaded()
    use_compiled()


def compiled() -> bool:
    """Whether :func:`use_compiled` switched this process to the numba loops."""
    return _compiled is not None


_compiled = None
