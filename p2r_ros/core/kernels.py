"""The per-frame kernels of tracking and lifting: depth sampling, lifting, the Lucas-Kanade window, its
forward-backward verdict and the drift check.

Two implementations give the same results bit for bit (``test/test_kernels.py`` checks each against the
other): numpy statements here, the default, and the same work as numba loops
(:mod:`p2r_ros.core.kernels_compiled`), which :func:`use_compiled` switches to. The loops save about
0.1 ms a frame, which counts when a rescoring worker scores thousands of frames a second, and cost a process
about 120 MB (numba and LLVM), which counts on a robot's computer. So offline scoring (:func:`score_episode
<p2r_ros.rescore.score_episode>`, the benches) compiles them, and the live node keeps numpy: at 30 Hz, 0.1 ms
is 0.3 % of a frame.

Callers use the documented wrappers in :mod:`p2r_ros.core.geometry` and :mod:`p2r_ros.core.track`, which
call these through the module (``kernels.lift(...)``), so that :func:`use_compiled` reaches them.
"""

from __future__ import annotations

import functools
import math
import sys
import types

import numpy as np

_NO_DEPTH = 1e30  # sorts after every valid depth (max_depth_m <= 1000); never read for a window with one
_NAMES = ('sample_depth', 'lift', 'window', 'lk_verdict', 'hide_drifted')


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
