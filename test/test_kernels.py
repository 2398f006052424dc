"""The per-frame kernels: numpy statements (the default) and numba loops (``kernels.use_compiled``), each against
plain statements of the computation, and the two against each other bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from p2r_ros.core import kernels
from p2r_ros.core.geometry import lift_points, sample_depth, unproject


def _depth_reference(depth, points, lo, hi, r=2):
    h, w = depth.shape
    out = np.full(len(points), np.nan)
    for i, (u, v) in enumerate(points):
        if not np.isfinite([u, v]).all():
            continue
        cu, cv = int(np.clip(np.rint(u), 0, w - 1)), int(np.clip(np.rint(v), 0, h - 1))
        ys = np.clip(np.arange(cv - r, cv + r + 1), 0, h - 1)
        xs = np.clip(np.arange(cu - r, cu + r + 1), 0, w - 1)
        win = depth[np.ix_(ys, xs)].astype(np.float64).ravel()
        ok = win[(win > 0) & (win >= lo) & (win <= hi)]
        if ok.size:
            out[i] = np.percentile(ok, 25)
    return out


@pytest.fixture
def scene():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 3.0, (40, 50)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = np.nan
    depth[rng.random(depth.shape) < 0.1] = 0.0
    depth[:6, :6] = np.nan  # a hole wider than the window
    pts = rng.uniform(-3, 53, (300, 2)).astype(np.float32)
    pts[:3] = [[2, 2], [np.nan, 4], [1, np.inf]]
    K = np.array([[55.0, 0, 24.5], [0, 57.0, 19.5], [0, 0, 1]])
    return depth, pts, K


def test_sample_depth_is_the_windowed_25th_percentile(scene):
    depth, pts, _ = scene
    got = sample_depth(depth, pts, min_depth=0.5, max_depth=2.5)
    want = _depth_reference(depth, pts, 0.5, 2.5)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.isnan(got[:3]).all()


def test_lift_is_unproject_of_sample_depth_and_holds_rows(scene):
    depth, pts, K = scene
    z = sample_depth(depth, pts, min_depth=0.05, max_depth=10.0)
    want = unproject(pts.astype(np.float64), z, K)
    got = lift_points(depth, K, pts, min_depth=0.05, max_depth=10.0)
    np.testing.assert_array_equal(got, want)  # the same arithmetic, bit for bit
    hold = np.arange(len(pts) * 3, dtype=np.float64).reshape(-1, 3)
    held = lift_points(depth, K, pts, min_depth=0.05, max_depth=10.0, hold=hold)
    bad = ~np.isfinite(want).all(axis=1)
    assert bad.any()
    np.testing.assert_array_equal(held[bad], hold[bad])
    np.testing.assert_array_equal(held[~bad], want[~bad])


def test_lk_verdict_and_window():
    rng = np.random.default_rng(5)
    n, w, h = 64, 90, 70
    prev = rng.uniform(0, 80, (n, 2)).astype(np.float32)
    p1 = (prev - [8, 4] + rng.normal(0, 3, (n, 2))).astype(np.float32).reshape(-1, 1, 2)
    p0r = (prev - [8, 4] + rng.normal(0, 0.8, (n, 2))).astype(np.float32).reshape(-1, 1, 2)  # the way back
    st1, st2 = (rng.random((n, 1)) > 0.1).astype(np.uint8), (rng.random((n, 1)) > 0.1).astype(np.uint8)
    new, vis = kernels.lk_verdict(prev, p1, p0r, st1, st2, 8, 4, w, h, 1.0)
    off = np.array([8, 4], np.float32)
    want_new = p1.reshape(-1, 2) + off
    fb = np.sqrt(((p0r.reshape(-1, 2) + off - prev) ** 2).sum(axis=1))
    inside = ((want_new >= 0) & (want_new <= np.array([w - 1, h - 1], np.float32))).all(axis=1)
    np.testing.assert_array_equal(new, want_new)
    np.testing.assert_array_equal(vis, (st1 & st2).ravel().astype(bool) & (fb < 1.0) & inside)
    assert 0 < vis.sum() < n
    pts = np.array([[30.5, 20.2], [np.nan, 1.0], [45.9, 33.0]], np.float32)
    assert kernels.window(pts, 10, 4, w, h) == (20, 8, 57, 44)  # corner on a multiple of 4
    assert kernels.window(np.full((2, 2), np.nan, np.float32), 10, 4, w, h) == (0, 0, w, h)


def test_hide_drifted_is_normalized_cross_correlation():
    rng = np.random.default_rng(7)
    ref = rng.normal(0, 20, (6, 5, 5)).astype(np.float32)
    a = ref.reshape(6, -1) - ref.reshape(6, -1).mean(axis=1, keepdims=True)
    na = np.sqrt((a * a).sum(axis=1))
    patches = np.stack([ref[0] * 2 + 5, -ref[1], rng.normal(0, 20, (5, 5)), ref[3] + rng.normal(0, 4, (5, 5))])
    patches = patches.astype(np.float32)
    visible = np.ones(6, bool)
    kernels.hide_drifted(visible, np.array([0, 1, 2, 3]), a, na, patches, 0.5)
    # 0: same pattern (gain and offset), 1: inverted, 2: unrelated, 3: noisy copy; 4 and 5 not checked.
    assert visible.tolist() == [True, False, False, True, True, True]
    flat = np.zeros((1, 25), np.float32)
    v = np.ones(1, bool)
    kernels.hide_drifted(v, np.array([0]), flat, np.zeros(1, np.float32), np.full((1, 5, 5), 3.0, np.float32), 0.5)
    assert v[0]  # two flat patches correlate 1


def _both(call):
    """``call(module)`` with the numpy kernels and with the compiled ones (the tests' session has switched the
    module's names to the compiled ones: conftest)."""
    from p2r_ros.core import kernels_compiled

    return call(kernels.numpy_kernels), call(kernels_compiled)


def _hidden(module, idx, ref, ref_norm, patches, threshold=0.5):
    visible = np.ones(len(ref), bool)
    module.hide_drifted(visible, idx, ref, ref_norm, patches, threshold)
    return visible


def test_numpy_and_compiled_kernels_agree_bit_for_bit(scene):
    depth, pts, K = scene
    rng = np.random.default_rng(11)
    for d in (depth, np.where(np.isnan(depth), 0, depth)):
        for p in (pts, pts.astype(np.float64), pts[:1], pts[:0]):
            a, b = _both(lambda m: m.sample_depth(d, p.astype(np.float64), 0.5, 2.5, 2))
            np.testing.assert_array_equal(a, b)
            hold = rng.normal(size=(len(p), 3))
            for keep in (hold, np.zeros((0, 3))):
                a, b = _both(lambda m: m.lift(d, K, p, 0.05, 10.0, 2, keep))
                np.testing.assert_array_equal(a, b)
    for p in (pts, pts[3:], np.full((2, 2), np.nan, np.float32), pts[3:4], pts[:0]):
        a, b = _both(lambda m: m.window(p, 10, 4, 50, 40))
        assert a == b
    n = 200
    prev = rng.uniform(-2, 52, (n, 2)).astype(np.float32)
    prev[0] = np.nan
    p1 = (prev + rng.normal(0, 2, (n, 2))).astype(np.float32).reshape(-1, 1, 2)
    p0r = (prev + rng.normal(0, 0.7, (n, 2))).astype(np.float32).reshape(-1, 1, 2)
    st1, st2 = (rng.random((n, 1)) > 0.1).astype(np.uint8), (rng.random((n, 1)) > 0.1).astype(np.uint8)
    (na, va), (nc, vc) = _both(lambda m: m.lk_verdict(prev, p1, p0r, st1, st2, 3, 2, 50, 40, 1.0))
    np.testing.assert_array_equal(na, nc)
    np.testing.assert_array_equal(va, vc)
    ref = rng.normal(0, 20, (n, 49)).astype(np.float32)
    ref[:5] = 0  # flat
    ref = ref - ref.mean(axis=1, keepdims=True)
    ref_norm = np.sqrt((ref * ref).sum(axis=1)).astype(np.float32)
    patches = (ref.reshape(n, 7, 7) + rng.normal(0, 25, (n, 7, 7))).astype(np.float32)
    patches[:3] = 4.0
    idx = np.arange(n)
    va, vc = _both(lambda m: _hidden(m, idx, ref, ref_norm, patches))
    np.testing.assert_array_equal(va, vc)
    assert 0 < va.sum() < n


def test_the_drift_check_agrees_at_thresholds_equal_to_each_patchs_own_correlation():
    """Both compute the correlation to the last bit (sums in order along each row, as the loop adds them): at a
    threshold equal to a patch's correlation, or one ulp above it, the verdicts are the same."""
    from p2r_ros.core import kernels_compiled

    rng = np.random.default_rng(2)
    n = 400
    ref = rng.uniform(0, 255, (n, 81)).astype(np.float32)
    ref = (ref - ref.mean(axis=1, keepdims=True)).astype(np.float32)
    ref_norm = np.sqrt((ref.astype(np.float64) ** 2).sum(axis=1)).astype(np.float32)
    patches = (ref.reshape(n, 9, 9) * 0.3 + rng.uniform(0, 255, (n, 9, 9))).astype(np.float32)
    idx = np.arange(n)
    p = patches.reshape(n, -1).astype(np.float64)
    c = p - (np.cumsum(p, axis=1)[:, -1] / 81)[:, None]
    ncc = np.cumsum(ref * c, axis=1)[:, -1] / np.maximum(ref_norm * np.sqrt(np.cumsum(c * c, axis=1)[:, -1]), 1e-6)
    for thr in ncc:
        for t in (float(thr), float(np.nextafter(thr, 2.0))):
            np.testing.assert_array_equal(_hidden(kernels.numpy_kernels, idx, ref, ref_norm, patches, t),
                                          _hidden(kernels_compiled, idx, ref, ref_norm, patches, t))


def test_the_node_runs_without_numba():
    """The live node keeps the numpy kernels: numba and LLVM (about 120 MB) are not loaded with it."""
    import subprocess
    import sys

    code = ('import sys, p2r_ros.node, p2r_ros.live, p2r_ros.core.episode, p2r_ros.core.kernels as k; '
            'print(k.compiled(), "numba" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ['False', 'False'], out.stdout + out.stderr


def test_warm_up_compiles_what_the_pipeline_calls(scene):
    from p2r_ros.core import kernels_compiled

    depth, pts, K = scene
    assert kernels.use_compiled() and kernels.compiled()
    assert kernels.lift is kernels_compiled.lift
    view = depth.copy()
    view.flags.writeable = False  # as the node's zero-copy 32FC1 depth
    before = len(kernels.lift.signatures), len(kernels.sample_depth.signatures)
    for d in (depth, view):
        lift_points(d, K, pts, min_depth=0.05, max_depth=10.0)
        lift_points(d, K, pts.astype(np.float64), min_depth=0.05, max_depth=10.0, hold=np.zeros((len(pts), 3)))
        sample_depth(d, pts, min_depth=0.05, max_depth=10.0)
    assert (len(kernels.lift.signatures), len(kernels.sample_depth.signatures)) == before  # nothing compiled late


def _box_scene(angle: float = 0.0, shift: float = 0.0):
    """A depth image of a tilted plane with a box on it (turned by ``angle`` about the camera's axis and moved by
    ``shift`` sideways), 64x48, with holes; its intrinsics and the box's pixels."""
    h, w = 48, 64
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    c, s = np.cos(angle), np.sin(angle)
    xr, yr = c * x + s * y - shift, -s * x + c * y
    depth = 1.0 + 0.3 * y  # the plane, farther down the image
    box = (np.abs(xr) < 0.15) & (np.abs(yr + 0.05) < 0.12)
    depth = np.where(box, 0.85 + 0.2 * xr, depth).astype(np.float32)
    depth[5, 7] = np.nan
    depth[40, 50] = 0.0
    return depth, K, box


def test_numpy_and_compiled_surface_and_fit_agree():
    """The object tracker's kernels: the same surface points and normals bit for bit, and the same fit to 1e-9
    (the normal equations are summed in another order), the same score, on and off an agent mask."""
    from p2r_ros.core import kernels_compiled

    depth, K, box = _box_scene()
    moved, _, _ = _box_scene(angle=0.05, shift=0.02)
    v, u = np.nonzero(np.ones(depth.shape, bool))
    u, v = u.astype(np.intp), v.astype(np.intp)
    mask = np.zeros(depth.shape, bool)
    mask[20:30, 40:50] = True
    tol = np.geomspace(0.1, 0.02, 12)
    for hide in (np.zeros((0, 0), bool), mask):
        (Pa, Na), (Pc, Nc) = _both(lambda m: m.surface_at(depth, K, u, v, 0.1, 5.0, hide))
        np.testing.assert_array_equal(Pa, Pc)
        np.testing.assert_array_equal(Na, Nc)
        ok = np.isfinite(Pa).all(axis=1) & np.isfinite(Na).all(axis=1)
        assert 0.8 * len(u) < ok.sum() < len(u)  # the border, the holes and the mask are NaN
        ok &= box.ravel()  # the model: the box
        fits = _both(lambda m: m.icp_fit(Pa[ok], Na[ok], moved, hide, K, np.eye(3), np.zeros(3), 0.1, 5.0, np.nan,
                                         tol, 0.7, 10, 0.01, 0.3, 0.5))
        (Ra, ta, sa, ra), (Rc, tc, sc, rc) = fits
        np.testing.assert_allclose(Ra, Rc, atol=1e-9)
        np.testing.assert_allclose(ta, tc, atol=1e-9)
        assert sa == sc and 0.5 * ok.sum() < sa <= ok.sum()
        assert np.isclose(ra, rc, rtol=1e-9)
    assert kernels_compiled.icp_fit(Pa[ok][:5], Na[ok][:5], moved, mask, K, np.eye(3), np.zeros(3), 0.1, 5.0,
                                    np.nan, tol, 0.7, 10, 0.01, 0.3, 0.5)[2] == -np.inf  # too few pairs


def test_rotation_is_rodrigues():
    import cv2

    from p2r_ros.core import kernels_compiled

    rng = np.random.default_rng(4)
    for w in list(rng.normal(0, 0.3, (20, 3))) + [np.zeros(3), np.array([1e-13, 0, 0])]:
        a, b = kernels.rotation(w), kernels_compiled.rotation(w)
        np.testing.assert_allclose(a, cv2.Rodrigues(w.reshape(3, 1))[0], atol=1e-12)
        np.testing.assert_array_equal(a, b)


def test_a_scorer_that_fits_objects_compiles_the_kernels_when_it_warms_up():
    """The node warms its scorer up as the demo loads: with ``object_tracker: icp`` (the default; numpy's fit is
    too slow for 30 Hz) or ``object_placement`` (on by default: numpy's fits at the start take it over 150 ms at
    640x480) that switches the process to the compiled kernels, and without either it does not."""
    import subprocess
    import sys

    from conftest import BAGS

    # Per process, a scorer without either first: it must not compile them; then one with the one or the other.
    code = ('import sys; from p2r_ros.config import scorer_config; from p2r_ros.core import EpisodeScorer, kernels; '
            'from p2r_ros.io.demo_source import load_demo; demo = load_demo(sys.argv[1], scorer_config()); '
            'assert demo.groups is not None\n'
            'for cfg in ({"object_placement": False, "object_tracker": "none"}, eval(sys.argv[2])):\n'
            '    EpisodeScorer(demo, scorer_config(**cfg)).warm_up(); print(kernels.compiled())')
    demo = str(BAGS / 'drawer-open-v3' / 'demo_00')
    for second in ('{}', '{"object_placement": False}', '{"object_tracker": "none"}'):
        out = subprocess.run([sys.executable, '-c', code, demo, second], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0 and out.stdout.split() == ['False', 'True'], second + out.stdout + out.stderr
