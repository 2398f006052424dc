"""Rigid objects tracked as wholes in the depth image: projective point-to-plane ICP, one object at a time.

A point tracker follows each point's texture, and so it fails where P2R needs it most: on a textureless face
(a door's), and where the arm covers the object (it drags the point onto the arm). The demo's selection already
knows which points lie on one rigid object (their group), and an RGB-D camera sees that object's surface
whatever its texture. :class:`ObjectTracker` therefore tracks each group as one rigid body: the object's
surface near its points in the first frame is the model, and each new frame's depth image is fitted to it by
point-to-plane ICP with projective association (each model point is compared with the surface the camera sees
where the model point projects, as in KinectFusion). The group's points follow that motion; a point is hidden
where the camera sees something nearer than it (the arm in front), where its surface faces away, and where the
camera sees only farther surfaces around its pixel (the object is not where the fit put it).

- Association: a model point and the observed surface at its pixel pair up where their depths agree within a
  tolerance that shrinks from :data:`COARSE_TOLERANCE_M` to :data:`FINE_TOLERANCE_M` over the iterations
  (coarse to fine, for motions of a few centimetres between frames), and their normals agree.
- Three starts each frame: the previous pose, the previous pose moved on by the last frame's motion, and the
  step that the inner tracker's visible points show (their median); the fit that explains more of the
  model (pairs, less the model points the camera sees through) is kept.
- Damping keeps the directions the surface does not constrain (a plane sliding in itself) where they were.
- With ``grow`` (``object_model_growth``) the model takes in the surface that comes into view as the object
  moves, once it has moved with the object (:meth:`ObjectTracker._grow`): a door's first-frame face turns away
  as it swings, and a model of that face alone loses it.
- Frames without depth, and fits with too few pairs, hold the object where it was.

Points without a group (``-1``) are left to the inner tracker. The agent mask, where a frame has one and the
inner tracker uses it, keeps the agent's pixels out of the fit. Measured against the simulator's truth in
docs/benchmark_findings.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from p2r_ros.core import kernels
from p2r_ros.core.geometry import lift_points, project_points, sample_depth
from p2r_ros.core.track import PointTracker, TrackStep, mask_at, sample_image
from p2r_ros.core.types import Frame
from p2r_ros.errors import InputError

#: Pairs are first taken within this depth difference (m), ...
COARSE_TOLERANCE_M = 0.10
#: ... and at the last iteration within this (m). A point seen this much nearer than its object is covered.
FINE_TOLERANCE_M = 0.02
#: Gauss-Newton iterations per start.
ITERATIONS = 12
#: A pair's surface normals agree to at least this cosine.
MIN_NORMAL_COSINE = 0.7
#: Fewer pairs than this: the fit fails and the object holds its pose.
MIN_PAIRS = 10
#: Levenberg-Marquardt damping, a share of the normal equations' mean diagonal ...
DAMPING = 0.01
#: ... never below this share of the first fit's (an object seen at a grazing angle moves no easier).
DAMPING_FLOOR = 0.3
#: At most this many model points per object (a regular subsample of the surface near its points).
MAX_MODEL_POINTS = 2000
#: With ``widen``: a model of fewer points than this is widened (:meth:`ObjectTracker._model`), so that its fit keeps
#: :data:`MIN_PAIRS` with nine tenths of the object covered (points bunched on a drawer's handle, which the gripper
#: then takes) ...
MIN_MODEL_POINTS = 10 * MIN_PAIRS
#: ... to at most this many times its radius.
MAX_WIDENING = 2.0
#: The inner tracker's points moved further than this (m) in a frame: they left the object (its third start
#: is not tried).
MAX_INNER_STEP_M = 0.1
#: A rotation step larger than this (rad): the fit diverged.
MAX_ROTATION_STEP = 0.5
#: A point is seen only where the camera sees a surface within this depth (m) of it at its pixel or one beside
#: it: where it sees something farther, the point is not there (its object has moved on from a lost fit).
PRESENT_TOLERANCE_M = 3 * FINE_TOLERANCE_M
#: ... at most this many pixels from it (wider windows, tried, did not change the synthetic door).
PRESENT_RADIUS_PX = 1
#: With ``grow``: surface next to the model's, in depth within :data:`PRESENT_TOLERANCE_M` of it, is a candidate;
#: it joins the model once it has moved this far (m) with the object, seen where the fit puts it every frame ...
GROWTH_MOTION_M = 0.02
#: ... at most this many candidates at a time ...
MAX_CANDIDATES = 1000
#: ... and a model of at most this many points.
MAX_GROWN_POINTS = 2 * MAX_MODEL_POINTS
#: The depth tolerance of each iteration.
_TOLERANCES = np.geomspace(COARSE_TOLERANCE_M, FINE_TOLERANCE_M, ITERATIONS)
_NO_MASK = np.zeros((0, 0), bool)


def surface_at(depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, *, min_depth: float,
               max_depth: float, hide: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The surface the camera sees at integer pixels ``(u, v)``: ``(n, 3)`` camera-frame points and unit normals
    (towards the camera, from the four neighbours' depth), NaN where a depth is invalid or hidden, or at the
    image's border. Reads five depths a pixel, so that a fit costs what its model does, not the image."""
    # One type for each argument, as the kernels were compiled (:func:`p2r_ros.core.kernels_compiled.warm_up`).
    return kernels.surface_at(depth, np.array(K, np.float64), np.ascontiguousarray(u, np.intp),
                              np.ascontiguousarray(v, np.intp), float(min_depth), float(max_depth),
                              _NO_MASK if hide is None else np.ascontiguousarray(hide, bool))


def region_near(points: np.ndarray, depth: np.ndarray, radius: int, *, tolerance: float, min_depth: float,
                max_depth: float) -> np.ndarray:
    """``(H, W) bool``: the pixels within ``radius`` of a point whose depth is within ``tolerance`` of that
    point's (the point's own surface, not what lies behind its edge)."""
    h, w = depth.shape[:2]
    out = np.zeros((h, w), bool)
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    zs = sample_depth(depth, pts, min_depth=min_depth, max_depth=max_depth)
    keep = np.isfinite(zs) & np.isfinite(pts).all(axis=1)
    if not keep.any():
        return out
    pts, zs = pts[keep], zs[keep]
    # Every point's window at once: the pixels int(u) + dx, int(v) + dy with |dx|, |dy| <= radius.
    d = np.arange(-radius, radius + 1)
    shape = (len(pts), len(d), len(d))
    x = np.broadcast_to(pts[:, 0].astype(int)[:, None, None] + d[None, None, :], shape)
    y = np.broadcast_to(pts[:, 1].astype(int)[:, None, None] + d[None, :, None], shape)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    z = depth[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)]
    with np.errstate(invalid='ignore'):
        near = inside & ((x - pts[:, 0, None, None]) ** 2 + (y - pts[:, 1, None, None]) ** 2 <= radius ** 2) & (
            np.abs(z - zs[:, None, None]) <= tolerance)
    out[y[near], x[near]] = True
    return out


def surface_model(region: np.ndarray, depth: np.ndarray, K: np.ndarray, *, depth_range: tuple[float, float],
                  hide: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """A model of the surface seen in ``region`` (``(H, W) bool``): at most :data:`MAX_MODEL_POINTS` of its pixels, a
    regular subsample, where depth and normals are valid (and not ``hide``): ``(m, 3)`` camera-frame points and
    normals, ``(m, 2) int`` their pixels, and the subsample's pixel spacing."""
    lo, hi = depth_range
    rv, ru = np.nonzero(region)
    spacing = max(1, int(np.ceil(np.sqrt(len(ru) / MAX_MODEL_POINTS))))
    if len(ru) > MAX_MODEL_POINTS:
        pick = np.linspace(0, len(ru) - 1, MAX_MODEL_POINTS).astype(int)
        ru, rv = ru[pick], rv[pick]
    X0, N0 = surface_at(depth, K, ru, rv, min_depth=lo, max_depth=hi, hide=hide)
    ok = np.isfinite(X0).all(axis=1) & np.isfinite(N0).all(axis=1)
    return X0[ok], N0[ok], np.stack([ru[ok], rv[ok]], axis=1), spacing


def hull_around(points: np.ndarray, shape: tuple[int, int], margin: int) -> np.ndarray:
    """``(H, W) bool``: the pixels within ``margin`` of the convex hull of ``(n, 2)`` pixel points."""
    import cv2

    mask = np.zeros(shape, np.uint8)
    pts = np.asarray(points, np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return mask.astype(bool)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.rint(pts).astype(np.int32)), 1)
    return _dilate_disk(mask, margin) if margin > 0 else mask.astype(bool)


def _dilate_disk(mask: np.ndarray, radius: int) -> np.ndarray:
    """``(H, W) bool``: the ``uint8`` ``mask`` grown by a disk of ``radius`` pixels."""
    import cv2

    return cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))) > 0


def in_image(uv: np.ndarray, h: int, w: int) -> np.ndarray:
    """``(n,) bool``: the ``(n, 2)`` pixels that are finite and within an ``h`` x ``w`` image."""
    with np.errstate(invalid='ignore'):
        return np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) \
            & (uv[:, 1] <= h - 1)


class _Object:
    """One rigid object's model (surface points and normals in the first frame) and pose."""

    def __init__(self, X0: np.ndarray, N0: np.ndarray, queries: np.ndarray, query_normals: np.ndarray) -> None:
        self.X0, self.N0 = X0, N0
        self.queries, self.query_normals = queries, query_normals
        self.R, self.t = np.eye(3), np.zeros(3)
        self.velocity: tuple[np.ndarray, np.ndarray] | None = None
        self.ref_trace: float | None = None
        #: The model's pixel spacing in the first frame (it is a regular subsample of the surface there).
        self.spacing_px = 1
        #: With ``grow``: the candidates, in the model's frame (:meth:`ObjectTracker._grow`), their normals, and
        #: where each was in the camera frame when it was taken in.
        self.cand = np.zeros((0, 3))
        self.cand_normals = np.zeros((0, 3))
        self.cand_first = np.zeros((0, 3))


class ObjectTracker:
    """Tracks each group of points as one rigid object by ICP on the depth image; other points by ``inner``.

    Args:
        inner: the point tracker for the points without a group, and for every point in frames without depth.
        groups: ``(n,) int`` the object of each point given to :meth:`start` (-1: none).
        radius_px: the model is the object's surface within this of its points in the first frame ...
        hull_margin_px: ... and within this of their convex hull (None: anywhere), so that it takes in less of
            what lies around the object (a door's frame, a drawer's cabinet), which would hold the fit back.
        min_depth, max_depth: valid depth range (m).
        use_agent_mask: keep the pixels of a frame's agent mask out of the fit.
        grow: the model takes in the surface that comes into view as the object moves (:meth:`_grow`): a door's
            edge as its face turns away, a drawer's sides as it opens.
        widen: a model with fewer than :data:`MIN_MODEL_POINTS` points is widened (:meth:`_model`).
    """

    latency_frames = 0

    def __init__(self, inner: PointTracker, groups: np.ndarray, *, radius_px: int, min_depth: float,
                 max_depth: float, use_agent_mask: bool = True, hull_margin_px: int | None = None,
                 grow: bool = False, widen: bool = False) -> None:
        self.inner = inner
        self.name = f'{inner.name}+objects'
        self.groups = np.asarray(groups, int)
        self.radius = max(1, int(radius_px))
        self.hull_margin = None if hull_margin_px is None else max(0, int(hull_margin_px))
        self.depth_range = (float(min_depth), float(max_depth))
        self.use_agent_mask = bool(use_agent_mask)
        self.grow = bool(grow)
        self.widen = bool(widen)
        self._objects: dict[int, _Object] = {}
        self._members: dict[int, np.ndarray] = {}
        self._K: np.ndarray | None = None
        self._points: np.ndarray | None = None
        #: ``(n, 3)`` camera-frame metres of the grouped points in the last frame (NaN for the others).
        self.points_3d: np.ndarray | None = None

    @property
    def models(self) -> dict[int, np.ndarray]:
        """Each object's model: ``{group: (m, 3)}`` points in the first frame's camera frame (with ``grow``, also
        those it took in later, where they would have been in that frame)."""
        return {g: obj.X0 for g, obj in self._objects.items()}

    def _hide(self, frame: Frame) -> np.ndarray | None:
        return frame.agent_mask.astype(bool) if self.use_agent_mask and frame.agent_mask is not None else None

    def start(self, frame: Frame, points: np.ndarray) -> None:
        pts = np.asarray(points, np.float32).reshape(-1, 2)
        if len(pts) != len(self.groups):
            msg = f'ObjectTracker: {len(pts)} points but {len(self.groups)} group labels; give one label a point'
            raise InputError(msg)
        self.inner.start(frame, pts)
        self._points = pts.copy()
        self._objects, self._members = {}, {}
        self.points_3d = np.full((len(pts), 3), np.nan)
        if not frame.has_3d:
            return
        K = np.array(frame.K, np.float64)  # a writable copy: the compiled kernels' type
        self._K = K
        lo, hi = self.depth_range
        hide = self._hide(frame)
        for g in np.unique(self.groups[self.groups >= 0]):
            members = np.flatnonzero(self.groups == g)
            X0, N0, spacing = self._model(pts[members], frame, hide)
            if len(X0) < MIN_PAIRS:
                continue
            q = lift_points(frame.depth, K, pts[members], min_depth=lo, max_depth=hi)
            ui, vi = np.rint(pts[members]).astype(int).T
            qn = surface_at(frame.depth, K, ui, vi, min_depth=lo, max_depth=hi)[1]
            obj = _Object(X0, N0, q, qn)
            obj.spacing_px = spacing
            self._objects[int(g)] = obj
            self._members[int(g)] = members
            self.points_3d[members] = q

    def _model(self, pts: np.ndarray, frame: Frame, hide: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
        """An object's model from its points ``pts`` in the first frame: its surface points and normals, and their
        pixel spacing. The surface within the radius of the points (and the margin of their hull); where that
        has fewer than :data:`MIN_MODEL_POINTS`, both are widened by a pixel at a time, up to
        :data:`MAX_WIDENING` times the radius."""
        lo, hi = self.depth_range
        widest = int(np.ceil(MAX_WIDENING * self.radius))
        for extra in range(0, max(1, widest - self.radius + 1)):
            region = region_near(pts, frame.depth, self.radius + extra, tolerance=3 * FINE_TOLERANCE_M,
                                 min_depth=lo, max_depth=hi)
            if self.hull_margin is not None:
                region &= hull_around(pts, region.shape, self.hull_margin + extra)
            X0, N0, _, spacing = surface_model(region, frame.depth, self._K, depth_range=self.depth_range, hide=hide)
            if len(X0) >= MIN_MODEL_POINTS or not self.widen:
                break
        return X0, N0, spacing

    def correct(self, which: np.ndarray, points: np.ndarray) -> None:
        """Move points ``which`` to ``points`` for the inner tracker (an object's points follow its pose; the
        corrections of a rigid filter that holds an object also reset the inner tracker's points, the fit's third
        start: without them tier A ranks worse, docs/benchmark_findings.md)."""
        correct = getattr(self.inner, 'correct', None)
        if correct is not None:
            correct(which, points)

    def step(self, frame: Frame) -> TrackStep:
        if self._points is None:
            msg = 'tracker stepped before start(); call start(first_frame, points) first'
            raise InputError(msg)
        s = self.inner.step(frame)
        points, visible = s.points.copy(), s.visible.copy()
        if not self._objects or not frame.has_3d or self._K is None:
            for g, members in self._members.items():  # no depth: the objects hold where they were
                points[members], visible[members] = self._points[members], False
            self._points = points
            return TrackStep(points, visible)
        h, w = frame.size
        hide = self._hide(frame)
        for g, obj in self._objects.items():
            members = self._members[g]
            self._fit(obj, frame, hide, self._inner_motion(obj, frame, s.points[members], s.visible[members]))
            if self.grow and obj.velocity is not None:  # the fit held (a failed one clears the velocity)
                self._grow(obj, frame, hide)
            X = obj.queries @ obj.R.T + obj.t
            uv = project_points(X, self._K)
            ok = np.isfinite(uv).all(axis=1)
            points[members] = np.where(ok[:, None], uv, self._points[members])
            visible[members] = self._seen(frame, X, uv, obj.query_normals @ obj.R.T, hide) & ok
            self.points_3d[members] = X
        np.clip(points[:, 0], 0, w - 1, out=points[:, 0])
        np.clip(points[:, 1], 0, h - 1, out=points[:, 1])
        self._points = points.astype(np.float32)
        return TrackStep(self._points.copy(), visible)

    def _seen(self, frame: Frame, X: np.ndarray, uv: np.ndarray, normals: np.ndarray,
              hide: np.ndarray | None) -> np.ndarray:
        """Visible: in the image, facing the camera, not on the agent (``hide``), nothing seen nearer, and the
        surface seen there (:meth:`_absent`)."""
        h, w = frame.size
        inside = in_image(uv, h, w)
        at = np.nan_to_num(uv)
        z = sample_image(frame.depth, at).astype(np.float64)
        with np.errstate(invalid='ignore'):
            covered = np.isfinite(z) & (z > 0) & (z < X[:, 2] - FINE_TOLERANCE_M)
            facing = ~((normals * X).sum(axis=1) > 0)  # NaN normals (a depth edge) count as facing
        return inside & ~covered & facing & ~self._absent(frame.depth, at, X[:, 2]) & ~mask_at(hide, uv)

    @staticmethod
    def _absent(depth: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Where the camera sees valid depth within :data:`PRESENT_RADIUS_PX` of each pixel (3x3) but none of it
        within :data:`PRESENT_TOLERANCE_M` of the point's depth ``z`` (no depth there at all says nothing)."""
        seen_any, present = np.zeros(len(uv), bool), np.zeros(len(uv), bool)
        steps = np.arange(-PRESENT_RADIUS_PX, PRESENT_RADIUS_PX + 1, dtype=np.float64)
        for du in steps:
            for dv in steps:
                seen = sample_image(depth, uv + np.array([du, dv], np.float32)).astype(np.float64)
                with np.errstate(invalid='ignore'):
                    valid = np.isfinite(seen) & (seen > 0)
                    seen_any |= valid
                    present |= valid & (np.abs(seen - z) <= PRESENT_TOLERANCE_M)
        return seen_any & ~present

    def _inner_motion(self, obj: _Object, frame: Frame, points: np.ndarray,
                      visible: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose moved by the median step that the inner tracker's visible points show from it, or None
        (a translation: a few points on a handle lie on a line, which leaves a rotation about it free)."""
        lo, hi = self.depth_range
        X = lift_points(frame.depth, self._K, points, min_depth=lo, max_depth=hi)
        ok = visible & np.isfinite(X).all(axis=1) & np.isfinite(obj.queries).all(axis=1)
        if ok.sum() < 3:
            return None
        step = np.median(X[ok] - (obj.queries[ok] @ obj.R.T + obj.t), axis=0)
        if np.linalg.norm(step) > MAX_INNER_STEP_M:  # the points slid off the object onto what lies behind it
            return None
        return obj.R, obj.t + step

    def _fit(self, obj: _Object, frame: Frame, hide: np.ndarray | None,
             inner: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        R0, t0 = obj.R, obj.t
        starts = [(R0, t0)]
        if obj.velocity is not None:
            dR, dt = obj.velocity
            starts.append((dR @ R0, dR @ t0 + dt))
        if inner is not None:
            starts.append(inner)
        distinct = [starts[0]]
        for R, t in starts[1:]:  # the same start gives the same fit
            if all(np.abs(R - Rd).max() > 1e-9 or np.abs(t - td).max() > 1e-9 for Rd, td in distinct):
                distinct.append((R, t))
        fits = [self._icp(obj, frame.depth, hide, R, t) for R, t in distinct]
        R, t, score = max(fits, key=lambda f: f[2])
        if not np.isfinite(score):
            obj.velocity = None
            return
        dR = R @ R0.T
        obj.velocity = (dR, t - dR @ t0)
        obj.R, obj.t = R, t

    def _grow(self, obj: _Object, frame: Frame, hide: np.ndarray | None) -> None:
        """Grow the model by the surface that comes into view as the object moves, after a fit that held.

        Candidates are the pixels within the model's radius of its points that the camera sees where the fit
        puts them, not already near one of them, and within :data:`PRESENT_TOLERANCE_M` in depth of the nearest
        (the object's surface goes on; a wall behind it does not), on the model's pixel spacing; never the
        agent's (``hide``). Each frame a candidate is moved with the object: where the camera sees nothing there
        within :data:`FINE_TOLERANCE_M`, or a surface whose normal disagrees, it is dropped (what stays put as
        the object moves away: the door's frame, the table); where something nearer covers it, it waits. Once
        it has moved :data:`GROWTH_MOTION_M` with the object, always seen where the fit put it, it joins the
        model if its first pixel now shows something farther than it was there (the object has left that pixel),
        and is dropped if not: a static plane that the motion slides within looks the same under both motions
        (without this test, tier D's door took in its frame). Candidates never act in the fit."""
        import cv2

        h, w = frame.size
        lo, hi = self.depth_range
        K = self._K
        if len(obj.cand):  # the candidates' test: seen where the object's motion puts them
            X, N = obj.cand @ obj.R.T + obj.t, obj.cand_normals @ obj.R.T
            uv = project_points(X, K)
            fin = np.isfinite(uv).all(axis=1)
            ui, vi = np.where(fin[:, None], np.rint(uv), -1).astype(int).T
            S, SN = surface_at(frame.depth, K, ui, vi, min_depth=lo, max_depth=hi, hide=hide)
            with np.errstate(invalid='ignore'):
                seen = np.abs(S[:, 2] - X[:, 2]) <= FINE_TOLERANCE_M
                agree = seen & ((SN * N).sum(axis=1) >= MIN_NORMAL_COSINE)
                covered = S[:, 2] < X[:, 2] - FINE_TOLERANCE_M
            unknown = ~np.isfinite(S[:, 2]) | covered | (seen & ~np.isfinite(SN).all(axis=1))
            # Decided once moved far enough: the object's if its first pixel no longer shows it where it was
            # (else it may be what stays put, a plane that the motion slides within: dropped).
            decided = agree & (np.linalg.norm(X - obj.cand_first, axis=1) >= GROWTH_MOTION_M)
            fu, fv = np.rint(project_points(obj.cand_first, K)).astype(int).T
            F = surface_at(frame.depth, K, fu, fv, min_depth=lo, max_depth=hi, hide=hide)[0]
            with np.errstate(invalid='ignore'):
                stayed = ~(F[:, 2] > obj.cand_first[:, 2] + FINE_TOLERANCE_M)  # the same, nearer, or no depth
            join = decided & ~stayed
            keep = (agree | unknown) & ~decided
            room = MAX_GROWN_POINTS - len(obj.X0)
            if join.any() and room > 0:
                idx = np.flatnonzero(join)[:room]
                obj.X0 = np.ascontiguousarray(np.concatenate([obj.X0, obj.cand[idx]]))
                obj.N0 = np.ascontiguousarray(np.concatenate([obj.N0, obj.cand_normals[idx]]))
            obj.cand, obj.cand_normals, obj.cand_first = obj.cand[keep], obj.cand_normals[keep], obj.cand_first[keep]
        if len(obj.X0) >= MAX_GROWN_POINTS or len(obj.cand) >= MAX_CANDIDATES:
            return
        # New candidates: next to the model's points that the camera sees where the fit put them.
        X = obj.X0 @ obj.R.T + obj.t
        uv = project_points(X, K)
        inside = in_image(uv, h, w)
        ui, vi = np.rint(uv[inside]).astype(int).T
        z = frame.depth[vi, ui].astype(np.float64)
        with np.errstate(invalid='ignore'):
            paired = np.abs(z - X[inside, 2]) <= FINE_TOLERANCE_M
        if not paired.any():
            return
        spacing = obj.spacing_px
        # The work is done in the box around the model's pixels (a frame at 640x480 costs what the object does).
        pad = self.radius + spacing + 1
        x0, x1 = max(0, ui.min() - pad), min(w, ui.max() + pad + 1)
        y0, y1 = max(0, vi.min() - pad), min(h, vi.max() + pad + 1)
        bh, bw = y1 - y0, x1 - x0
        model_depth = np.zeros((bh, bw), np.float32)
        model_depth[vi[paired] - y0, ui[paired] - x0] = X[inside][paired, 2]
        taken = np.zeros((bh, bw), np.uint8)
        taken[vi - y0, ui - x0] = 1
        if len(obj.cand):
            cuv = project_points(obj.cand @ obj.R.T + obj.t, K)
            cuv = np.rint(cuv[np.isfinite(cuv).all(axis=1)]).astype(int) - [x0, y0]
            cuv = cuv[(cuv[:, 0] >= 0) & (cuv[:, 0] < bw) & (cuv[:, 1] >= 0) & (cuv[:, 1] < bh)]
            taken[cuv[:, 1], cuv[:, 0]] = 1
        near = _dilate_disk((model_depth > 0).astype(np.uint8), self.radius)
        near &= ~_dilate_disk(taken, spacing)
        near[(np.arange(y0, y1) % spacing) != 0] = False
        near[:, (np.arange(x0, x1) % spacing) != 0] = False
        if hide is not None:
            near &= ~hide[y0:y1, x0:x1]
        cv, cu = np.nonzero(near)
        if len(cu) == 0:
            return
        # The depth of the nearest paired model point (a distance transform's labels name it).
        _, labels = cv2.distanceTransformWithLabels((model_depth <= 0).astype(np.uint8), cv2.DIST_L2, 3,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        ly, lx = np.nonzero(model_depth > 0)
        lookup = np.zeros(labels.max() + 1, np.float32)
        lookup[labels[ly, lx]] = model_depth[ly, lx]
        nearest = lookup[labels[cv, cu]]
        cu, cv = cu + x0, cv + y0
        Xt, Nt = surface_at(frame.depth, K, cu, cv, min_depth=lo, max_depth=hi, hide=hide)
        with np.errstate(invalid='ignore'):
            ok = np.isfinite(Xt).all(axis=1) & np.isfinite(Nt).all(axis=1) & \
                (np.abs(Xt[:, 2] - nearest) <= PRESENT_TOLERANCE_M)
        ok &= np.cumsum(ok) <= MAX_CANDIDATES - len(obj.cand)
        if ok.any():
            obj.cand = np.concatenate([obj.cand, (Xt[ok] - obj.t) @ obj.R])
            obj.cand_normals = np.concatenate([obj.cand_normals, Nt[ok] @ obj.R])
            obj.cand_first = np.concatenate([obj.cand_first, Xt[ok]])

    def _icp(self, obj: _Object, depth: np.ndarray, hide: np.ndarray | None, R: np.ndarray,
             t: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """One fit of ``obj`` from ``(R, t)`` (:func:`fit_pose`), which keeps the object's damping reference."""
        R, t, score, ref = fit_pose(obj.X0, obj.N0, depth, self._K, R, t, depth_range=self.depth_range, hide=hide,
                                    ref_trace=obj.ref_trace)
        if np.isfinite(ref):
            obj.ref_trace = float(ref)
        return R, t, score


def fit_pose(X0: np.ndarray, N0: np.ndarray, depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, *,
             depth_range: tuple[float, float], hide: np.ndarray | None = None,
             ref_trace: float | None = None) -> tuple[np.ndarray, np.ndarray, float, float]:
    """One coarse-to-fine point-to-plane fit of a model (points ``X0``, normals ``N0``) to ``depth`` from ``(R, t)``
    (:func:`p2r_ros.core.kernels.icp_fit`): the pose, its score (the pairs, less the model points the camera sees
    through; -inf where it failed), and the damping reference (NaN ``ref_trace``: set by this fit)."""
    lo, hi = depth_range
    ref = np.nan if ref_trace is None else ref_trace
    return kernels.icp_fit(X0, N0, depth, _NO_MASK if hide is None else hide, np.asarray(K, np.float64),
                           np.ascontiguousarray(R, np.float64), np.asarray(t, np.float64), lo, hi, ref, _TOLERANCES,
                           MIN_NORMAL_COSINE, MIN_PAIRS, DAMPING, DAMPING_FLOOR, MAX_ROTATION_STEP)


def tracks_objects(config: Any, groups: np.ndarray | None) -> bool:
    """Whether ``config`` asks for the object tracker (``object_tracker: icp``) and some point has a group."""
    return getattr(config, 'object_tracker', 'none') == 'icp' and groups is not None and \
        bool((np.asarray(groups) >= 0).any())


def object_tracker(inner: PointTracker, groups: np.ndarray | None, frame_width: int, config: Any, *,
                   use_agent_mask: bool) -> PointTracker:
    """``inner`` wrapped in an :class:`ObjectTracker` where :func:`tracks_objects`; else ``inner`` itself. The
    model's radius is ``config.object_model_radius`` seed-grid steps, and its margin outside the points' hull
    ``config.object_model_margin``."""
    if not tracks_objects(config, groups):
        return inner
    step = frame_width / config.grid_size
    radius = int(np.ceil(config.object_model_radius * step))
    margin = int(round(config.object_model_margin * step))
    return ObjectTracker(inner, groups, radius_px=radius, min_depth=config.min_depth_m, max_depth=config.max_depth_m,
                         use_agent_mask=use_agent_mask, hull_margin_px=margin if margin < radius else None,
                         grow=getattr(config, 'object_model_growth', False),
                         widen=getattr(config, 'object_model_widen', False))
