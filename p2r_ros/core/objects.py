"""The objects a demo moves, found as rigid motions in 3-D (RGB-D demos).

A tracker alone cannot tell an object point from a background point that the arm passed over
and dragged along, and it cannot follow a textureless face (a Meta-World door is one flat
colour). Depth can: a point that stayed put is seen again at its own depth wherever nothing
covers it, and a point on a moving object is seen where the object's motion puts it.

:func:`find_objects` works on seeds tracked through the demo (Lucas-Kanade, hidden where the
agent covers them), lifted to 3-D:

1. *Motions*: RANSAC over whole tracks (:func:`_dominant_motion`): the motion of three nearby
   moving seeds, fitted in every frame, that most moving seeds follow. It is fitted per frame to
   those seeds (:func:`_fit_per_frame`), then refined to the depth and the tracks together
   (:func:`refine_motion`: point-to-plane distances to the depth image and distances to the
   tracked 3-D positions, Gauss-Newton, frame by frame).
2. *Verdict per seed* (:func:`_members`): each seed is tested against "it stayed put" and "it
   moved with this object", frame by frame, by its track and by the depth seen where the
   hypothesis puts it (seen at its depth: support; seen behind where it should be:
   contradiction; covered: no evidence). A seed joins when the motion explains it and, in some
   frames, the depth shows it left its place; on a flat face that a translation keeps on itself,
   its surface region in the first frame (:func:`surface_regions`) decides.
3. A motion is kept when its points still lie on their surfaces at the end (:func:`_end_support`);
   tracks that moved together with no object behind them (dragged by the agent) are not.

The members' tracks are their object's motion applied to their first-frame 3-D points: on the
object through occlusions, and visible where the depth there agrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import cv2
import numpy as np

from p2r_ros.core.geometry import depth_tolerance, lift_points, unproject
from p2r_ros.core.geometry import project_points as project
from p2r_ros.core.rigid import kabsch, kabsch_batch
from p2r_ros.core.track import dilate_mask
from p2r_ros.core.types import Frame

#: At most this many objects are looked for.
MAX_OBJECTS = 2
#: At most this many groups of tracks that moved together are tried as objects.
MAX_ATTEMPTS = 4
#: An object needs at least this many member seeds.
MIN_MEMBERS = 3
#: The largest rotation (rad) and translation (m) of one Gauss-Newton step of :func:`refine_motion`.
MAX_STEP_RAD = 0.1
MAX_STEP_M = 0.02
#: Tracked positions farther than this from where the motion puts a point are not used (the depth's
#: pairs have a gate that shrinks with the iterations; tracks are robust-weighted instead).
TRACK_GATE_M = 0.15
#: An object's motion must still put most of its points on their surface at the end of the demo.
MIN_END_SUPPORT = 0.5


@dataclass
class ObjectMotions:
    """What :func:`find_objects` found.

    Attributes:
        group: ``(N,) int``, the object of each seed (0, 1, ...) or -1 (background, agent, unknown).
        rotations: ``(G, H, 3, 3)`` and translations ``(G, H, 3)``: object g's motion from the first
            frame to frame t, in the camera frame (metres).
        first_3d: ``(N, 3)`` the seeds in the first frame, metres (NaN without depth).
        tracks_3d: ``(H, N, 3)`` metres and tracks_2d ``(H, N, 2)`` pixels: members where their
            object's motion puts them (others NaN); visible ``(H, N) bool``: seen there.
        counts: how many seeds were candidates, members, static, contradicted.
    """

    group: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    first_3d: np.ndarray
    tracks_3d: np.ndarray
    tracks_2d: np.ndarray
    visible: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)


def depth_at(depth: np.ndarray, points: np.ndarray, *, min_depth: float, max_depth: float) -> np.ndarray:
    """``(n,)`` the depth of the nearest pixel to each ``(u, v)`` point (NaN where invalid or outside)."""
    h, w = depth.shape
    pts = np.asarray(points, np.float64)
    u = np.rint(pts[:, 0])
    v = np.rint(pts[:, 1])
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(len(pts), np.nan)
    z = depth[v[inside].astype(int), u[inside].astype(int)].astype(np.float64)
    z[~((z > 0) & (z >= min_depth) & (z <= max_depth))] = np.nan
    out[inside] = z
    return out


def depth_evidence(depth: np.ndarray, uv: np.ndarray, z: np.ndarray, covered: np.ndarray | None, *,
                   tolerance: np.ndarray, min_depth: float, max_depth: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whether a frame's depth supports or contradicts points expected at ``uv (n, 2)`` with depth ``z (n,)``.

    Over the 3x3 pixels around each point: *support* when one of them is within ``tolerance (n,)`` of
    ``z``; *contradiction* when every valid one is farther than ``z + tolerance`` (the camera sees
    past where the point should be); *occluded* otherwise, when a surface is in front of it. A point
    outside the image, or on a ``covered`` pixel (the agent), gives none of them. Returns three
    ``(n,) bool``: support, contradiction, occluded.
    """
    h, w = depth.shape
    n = len(z)
    support = np.zeros(n, bool)
    contra = np.zeros(n, bool)
    occluded = np.zeros(n, bool)
    ok = np.isfinite(uv).all(axis=1) & np.isfinite(z)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    if covered is not None:
        ok[ok] &= ~covered[np.rint(uv[ok, 1]).astype(int), np.rint(uv[ok, 0]).astype(int)]
    if not ok.any():
        return support, contra, occluded
    idx = np.flatnonzero(ok)
    u0 = np.rint(uv[idx, 0]).astype(int)
    v0 = np.rint(uv[idx, 1]).astype(int)
    all_behind = np.ones(len(idx), bool)
    any_valid = np.zeros(len(idx), bool)
    near = np.zeros(len(idx), bool)
    zi, tol = z[idx], tolerance[idx]
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            d = depth[np.clip(v0 + dv, 0, h - 1), np.clip(u0 + du, 0, w - 1)].astype(np.float64)
            valid = (d > 0) & (d >= min_depth) & (d <= max_depth)
            any_valid |= valid
            near |= valid & (np.abs(d - zi) <= tol)
            all_behind &= ~valid | (d > zi + tol)
    support[idx] = near
    contra[idx] = any_valid & all_behind
    occluded[idx] = any_valid & ~near & ~all_behind
    return support, contra, occluded


def _fit_per_frame(X: np.ndarray, ok: np.ndarray, members: np.ndarray, threshold: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame, the rigid motion of ``members`` from frame 0 (least squares on its inliers, twice).

    Returns ``R (H, 3, 3)``, ``t (H, 3)`` and ``(H,) bool`` whether the frame had enough members;
    frames without are filled from the nearest frame that had (identity before the first one).
    """
    H = X.shape[0]
    R = np.tile(np.eye(3), (H, 1, 1))
    t = np.zeros((H, 3))
    fitted = np.zeros(H, bool)
    for f in range(1, H):
        use = np.flatnonzero(members & ok[f])
        if len(use) < MIN_MEMBERS:
            continue
        P, Q = X[0, use], X[f, use]
        r, tt = kabsch(P, Q)
        for _ in range(2):
            inl = np.linalg.norm(P @ r.T + tt - Q, axis=1) < threshold[use]
            if inl.sum() < MIN_MEMBERS:
                break
            r, tt = kabsch(P[inl], Q[inl])
        R[f], t[f], fitted[f] = r, tt, True
    fitted[0] = True
    last = 0
    for f in range(H):  # hold the last fitted motion
        if fitted[f]:
            last = f
        else:
            R[f], t[f] = R[last], t[last]
    return R, t, fitted


def normal_map(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` unit surface normals of a depth image (camera frame, facing the camera; NaN where
    the depth or a neighbour's is missing)."""
    h, w = depth.shape
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    P = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=2)
    dx = np.full_like(P, np.nan)
    dy = np.full_like(P, np.nan)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    with np.errstate(invalid='ignore', divide='ignore'):
        n /= np.linalg.norm(n, axis=2, keepdims=True)
        flip = (n * P).sum(axis=2) > 0
    n[flip] *= -1.0
    return n


class _NormalMaps:
    """Each frame's :func:`normal_map`, made when first asked for and kept: every refinement of one search
    (:func:`refine_motion`) reads the same frames."""

    def __init__(self, frames: Sequence[Frame], K: np.ndarray) -> None:
        self._frames, self._K, self._maps = frames, K, {}

    def __getitem__(self, f: int) -> np.ndarray:
        if f not in self._maps:
            self._maps[f] = normal_map(self._frames[f].depth, self._K)
        return self._maps[f]


def _skew(p: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` cross-product matrices of ``(n, 3)`` vectors."""
    out = np.zeros((len(p), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -p[:, 2], p[:, 1]
    out[:, 1, 0], out[:, 1, 2] = p[:, 2], -p[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -p[:, 1], p[:, 0]
    return out


def _rotation(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation of the axis-angle vector ``omega (3,)``."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    Kx = _skew((omega / theta)[None])[0]
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def _align_frame(depth: np.ndarray, normals: np.ndarray, X0: np.ndarray, normals0: np.ndarray,
                 measured: np.ndarray, covered: np.ndarray | None, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                 tol: float, lo: float, hi: float, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton steps of one frame's object motion (see :func:`refine_motion`)."""
    h, w = depth.shape
    has_n = np.isfinite(normals0).all(axis=1)
    seen = np.isfinite(measured).all(axis=1)
    for it in range(iterations):
        gate = max(3 * tol, 0.05 * (0.6 ** it))
        P = X0 @ R.T + t
        uv = project(P, K)
        ui, vi = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        inside = np.isfinite(ui) & np.isfinite(vi) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & has_n
        idx = np.flatnonzero(inside)
        J_list, r_list = [], []
        if len(idx):
            uu, vv = ui[idx].astype(int), vi[idx].astype(int)
            keep = np.ones(len(idx), bool) if covered is None else ~covered[vv, uu]
            d = depth[vv, uu].astype(np.float64)
            keep &= np.isfinite(d) & (d >= lo) & (d <= hi) & (d > 0)
            Y = np.stack([(uu - K[0, 2]) * d / K[0, 0], (vv - K[1, 2]) * d / K[1, 1], d], axis=1)
            n = normals[vv, uu]
            keep &= np.isfinite(n).all(axis=1)
            keep &= np.linalg.norm(P[idx] - Y, axis=1) < gate
            keep &= (normals0[idx] @ R.T * n).sum(axis=1) > 0.5
            if keep.any():
                Pk, Yk, nk = P[idx][keep], Y[keep], n[keep]
                J_list.append(np.hstack([np.cross(Pk, nk), nk]))
                r_list.append(((Pk - Yk) * nk).sum(axis=1))
        if seen.any():
            near = seen & (np.linalg.norm(P - np.where(seen[:, None], measured, P), axis=1) < TRACK_GATE_M)
            if near.any():
                Pm, L = P[near], measured[near]
                J = np.concatenate([-_skew(Pm), np.broadcast_to(np.eye(3), (len(Pm), 3, 3))], axis=2)
                J_list.append(J.reshape(-1, 6))
                r_list.append((Pm - L).reshape(-1))
        if not J_list:
            break
        J = np.vstack(J_list)
        r = np.concatenate(r_list)
        if len(r) < 6:
            break
        wgt = np.minimum(1.0, tol / np.maximum(np.abs(r), 1e-12))  # Huber
        A = J.T @ (J * wgt[:, None])
        A += 1e-3 * np.trace(A) / 6 * np.eye(6)  # damped: directions the data leave free stay put
        delta = np.linalg.solve(A, -J.T @ (wgt * r))
        delta[:3] *= min(1.0, MAX_STEP_RAD / max(float(np.linalg.norm(delta[:3])), 1e-12))
        delta[3:] *= min(1.0, MAX_STEP_M / max(float(np.linalg.norm(delta[3:])), 1e-12))
        dR = _rotation(delta[:3])
        R = dR @ R
        t = dR @ t + delta[3:]
        if np.linalg.norm(delta) < 1e-5:
            break
    return R, t


def refine_motion(frames: Sequence[Frame], X0: np.ndarray, normals0: np.ndarray, measured: np.ndarray,
                  covered: list, R: np.ndarray, t: np.ndarray, config: Any, *, iterations: int = 10,
                  normals: Sequence[np.ndarray] | _NormalMaps | None = None) -> tuple[np.ndarray, np.ndarray]:
    """An object's motion through the demo, fitted frame by frame to the depth and the tracks.

    Each frame starts from the previous frame's motion, moved by the starting motion's change
    between the two frames, and takes Gauss-Newton steps on two kinds of residual: point-to-plane
    distances between the object's points where the motion puts them and the surface the depth
    image shows at their pixels (projective association; pairs farther apart than a shrinking
    gate, on the agent, or whose normals disagree are left out), and the 3-D distances to the
    points' tracked positions where the tracker saw them. Textureless faces are held by the depth,
    sliding along a face by the tracks.

    Args:
        X0: ``(m, 3)`` the object's points in the first frame, metres; normals0 ``(m, 3)`` their normals.
        measured: ``(H, m, 3)`` tracked 3-D positions (NaN where not seen).
        covered: per frame, ``(H, W) bool`` agent pixels or None.
        R, t: ``(H, 3, 3)``, ``(H, 3)`` the starting motion (frame 0, and the frame-to-frame changes).
        normals: each frame's :func:`normal_map`, where the caller has them (else made here).

    Returns:
        The refined ``R``, ``t``.
    """
    H = len(frames)
    K = np.asarray(frames[0].K, np.float64)
    lo, hi = config.min_depth_m, config.max_depth_m
    ok0 = np.isfinite(X0).all(axis=1)
    X0, normals0, measured = X0[ok0], normals0[ok0], measured[:, ok0]
    tol = depth_tolerance(config, float(np.nanmedian(X0[:, 2])))
    R0, t0 = R, t
    R, t = R.copy(), t.copy()
    for f in range(1, H):
        dR = R0[f] @ R0[f - 1].T
        Ri, ti = dR @ R[f - 1], dR @ (t[f - 1] - t0[f - 1]) + t0[f]
        depth = frames[f].depth
        n_f = normal_map(depth, K) if normals is None else normals[f]
        R[f], t[f] = _align_frame(depth, n_f, X0, normals0, measured[f], covered[f], Ri, ti, K,
                                  tol, lo, hi, iterations)
    return R, t


def find_objects(frames: Sequence[Frame], seeds: np.ndarray, tracks: np.ndarray, visible: np.ndarray,
                 agent: np.ndarray, config: Any, *, proposals: list[tuple[np.ndarray, np.ndarray]] | None = None,
                 draw: int = 0) -> ObjectMotions:
    """Find the rigidly moving objects of an RGB-D demo and which seeds lie on them.

    Args:
        frames: the demo, each with depth and K (and an agent mask where known).
        seeds: ``(N, 2)`` pixels in the first frame; tracks ``(H, N, 2)`` pixels and visible
            ``(H, N) bool`` from an occlusion-aware tracker (hidden where the agent covers a point).
        agent: ``(N,) bool`` seeds on the agent, never members.
        proposals: track sets ``[(tracks, visible), ...]`` whose coherent motions are tried as objects
            (default: ``tracks`` alone); every verdict is on ``tracks``.
        draw: the seed of the RANSAC's random draw (:func:`_dominant_motion`).
        config: the scorer's options (``min_motion_px``, ``min_depth_m``, ``max_depth_m``,
            ``depth_tolerance_m``, ``agent_mask_dilate_px``).
    """
    H, N = visible.shape
    K = np.asarray(frames[0].K, np.float64)
    lo, hi = config.min_depth_m, config.max_depth_m
    z0 = depth_at(frames[0].depth, seeds, min_depth=lo, max_depth=hi)
    X0 = unproject(np.asarray(seeds, np.float64), z0, K)

    def measured(tr: np.ndarray, vi: np.ndarray) -> np.ndarray:
        """``(H, N, 3)``: the tracked pixel's depth where the tracker saw the point (NaN elsewhere)."""
        out = np.full((H, N, 3), np.nan)
        out[0] = X0
        for f in range(1, H):
            seen = np.flatnonzero(vi[f])
            if len(seen):
                out[f, seen] = lift_points(frames[f].depth, frames[f].K, tr[f, seen], min_depth=lo, max_depth=hi)
        return out

    X = measured(tracks, visible)
    ok = np.isfinite(X).all(axis=2)
    f_px = float(K[0, 0])
    tol = depth_tolerance(config, np.nan_to_num(z0, nan=1.0))  # (N,)
    fit_threshold = tol + 1.5 * np.nan_to_num(z0, nan=1.0) / f_px  # a pixel and a half, plus depth noise
    usable = ~agent & np.isfinite(X0).all(axis=1)

    def moving(tr: np.ndarray, vi: np.ndarray) -> np.ndarray:
        """``(N,) bool``: usable seeds seen away from their start in two frames or more."""
        return usable & (((np.linalg.norm(tr - tr[0:1], axis=2) > config.min_motion_px) & vi).sum(axis=0) >= 2)

    disp_px = np.linalg.norm(tracks - tracks[0:1], axis=2)
    candidates = moving(tracks, visible)
    covered = [None if f.agent_mask is None else dilate_mask(f.agent_mask, config.agent_mask_dilate_px)
               for f in frames]
    group = np.full(N, -1)
    rotations, translations = [], []
    counts = {'candidates': int(candidates.sum())}
    ident = (np.tile(np.eye(3), (H, 1, 1)), np.zeros((H, 3)))
    static = _evidence(frames, X0, tracks, visible, covered, usable, tol, K, config, *ident)
    static_sup, static_con = static.counts()
    # How far each seed's track is from the seed, where the tracker saw it (NaN elsewhere).
    raw_static_err = np.where(visible, disp_px, np.nan)
    regions = surface_regions(frames[0], config)
    seed_region = regions[np.clip(np.rint(seeds[:, 1]).astype(int), 0, regions.shape[0] - 1),
                          np.clip(np.rint(seeds[:, 0]).astype(int), 0, regions.shape[1] - 1)]
    normals = _NormalMaps(frames, K)
    normals0 = normals[0]
    n0 = normals0[np.clip(np.rint(seeds[:, 1]).astype(int), 0, normals0.shape[0] - 1),
                  np.clip(np.rint(seeds[:, 0]).astype(int), 0, normals0.shape[1] - 1)]
    rng = np.random.default_rng(draw)
    lost = 0
    sets = [(X, ok, candidates)]
    for tr, vi in (proposals or [])[1:]:
        Xp = measured(tr, vi)
        sets.append((Xp, np.isfinite(Xp).all(axis=2), moving(tr, vi)))
    for Xs, oks, cands in sets:
        left = cands & (group < 0)
        attempts = 0
        while len(rotations) < MAX_OBJECTS and attempts < MAX_ATTEMPTS:
            attempts += 1
            members = _dominant_motion(Xs, oks, left, fit_threshold, rng)
            if members.sum() < MIN_MEMBERS:
                break
            R, t, _ = _fit_per_frame(Xs, oks, members, fit_threshold)
            joined = np.zeros(N, bool)
            for _ in range(2):  # fit the motion to the members, then take the members of that motion
                R, t = refine_motion(frames, X0[members], n0[members], Xs[:, members], covered, R, t, config,
                                     normals=normals)
                joined = _members(frames, X0, tracks, visible, covered, usable & (group < 0), tol, K, config, R, t,
                                  static, raw_static_err, seed_region)
                if joined.sum() < MIN_MEMBERS:
                    break
                members = joined
            left &= ~members
            if joined.sum() < MIN_MEMBERS:
                continue  # tracks that moved together without an object behind them (dragged by the agent)
            moved = np.linalg.norm(np.einsum('hij,nj->hni', R, X0[joined]) + t[:, None] - X0[joined][None], axis=2)
            if moved.max() < fit_threshold[joined].mean():
                continue
            if _end_support(frames, X0[joined], R, t, covered, tol[joined], K, config) < MIN_END_SUPPORT:
                lost += 1  # the motion lost the object before the end: its goal would be wrong
                continue
            group[joined] = len(rotations)
            rotations.append(R)
            translations.append(t)
            left &= ~joined
    G = len(rotations)
    counts['objects'] = G
    counts['lost_objects'] = lost
    counts['members'] = int((group >= 0).sum())
    counts['static'] = int((usable & (group < 0) & (static_con <= 0.15 * (static_sup + static_con))).sum())
    counts['regions'] = int(seed_region.max())
    # Members' tracks from their object's motion; visible where the depth there agrees.
    tracks_3d = np.full((H, N, 3), np.nan)
    tracks_2d = np.full((H, N, 2), np.nan)
    vis = np.zeros((H, N), bool)
    for g in range(G):
        m = np.flatnonzero(group == g)
        R, t = rotations[g], translations[g]
        for f in range(H):
            P = X0[m] @ R[f].T + t[f]
            uv = project(P, K)
            tracks_3d[f, m] = P
            tracks_2d[f, m] = uv
            vis[f, m] = depth_evidence(frames[f].depth, uv, P[:, 2], covered[f], tolerance=tol[m],
                                       min_depth=lo, max_depth=hi)[0]
    rot = np.stack(rotations) if G else np.zeros((0, H, 3, 3))
    trans = np.stack(translations) if G else np.zeros((0, H, 3))
    return ObjectMotions(group, rot, trans, X0, tracks_3d, tracks_2d, vis, counts)


@dataclass
class _Evidence:
    """Per frame and seed, what the depth and the track say of one motion hypothesis (``(H, N)`` each):
    depth support / contradiction / occlusion where the hypothesis puts the seed, and the distance (px)
    from the seed's track to that place where the tracker saw the seed (NaN elsewhere)."""

    support: np.ndarray
    contra: np.ndarray
    occluded: np.ndarray
    track_err: np.ndarray

    def counts(self) -> tuple[np.ndarray, np.ndarray]:
        """``(N,)`` frames that support and that contradict the hypothesis (a track within 1.5 px
        supports it, one beyond 3 px contradicts it, where the depth does not already decide)."""
        e = self.track_err
        with np.errstate(invalid='ignore'):
            s = self.support | (e < 1.5)
            c = self.contra | (~s & (e > 3.0))
        return s.sum(axis=0), c.sum(axis=0)


def _evidence(frames: Sequence[Frame], X0: np.ndarray, tracks: np.ndarray, visible: np.ndarray, covered: list,
              which: np.ndarray, tol: np.ndarray, K: np.ndarray, config: Any, R: np.ndarray, t: np.ndarray
              ) -> _Evidence:
    """The evidence for "seed i moved by ``(R, t)``" (``(H, 3, 3)``, ``(H, 3)``), for the seeds in ``which``."""
    H, N = visible.shape
    out = _Evidence(np.zeros((H, N), bool), np.zeros((H, N), bool), np.zeros((H, N), bool),
                    np.full((H, N), np.nan))
    idx = np.flatnonzero(which)
    if len(idx) == 0:
        return out
    Xu = X0[idx]
    for f in range(1, H):
        P = Xu @ R[f].T + t[f]
        uv = project(P, K)
        s, c, o = depth_evidence(frames[f].depth, uv, P[:, 2], covered[f], tolerance=tol[idx],
                                 min_depth=config.min_depth_m, max_depth=config.max_depth_m)
        out.support[f, idx], out.contra[f, idx], out.occluded[f, idx] = s, c, o
        # Behind another surface a tracker follows that surface: its track says nothing then.
        seen = visible[f, idx] & ~o & ~c
        out.track_err[f, idx[seen]] = np.linalg.norm(tracks[f, idx[seen]] - uv[seen], axis=1)
    return out


def surface_regions(frame: Frame, config: Any) -> np.ndarray:
    """``(H, W) int32``: connected regions of the first frame with no colour or depth edge inside (0 on
    edges and on the agent): each is a piece of one surface, which moves as one."""
    rgb = frame.rgb.astype(np.int16)
    z = np.nan_to_num(frame.depth.astype(np.float64), nan=0.0)
    tol = depth_tolerance(config, z)
    edge = z <= 0
    for dv, du in ((0, 1), (1, 0)):
        a = (slice(0, z.shape[0] - dv), slice(0, z.shape[1] - du))
        b = (slice(dv, None), slice(du, None))
        jump = np.abs(rgb[a] - rgb[b]).max(axis=2) > 24
        edge[a] |= jump
        edge[b] |= jump
    # A depth edge bends the surface (a slanted face only has a slope): the second difference.
    bend_u = np.abs(z[:, :-2] - 2 * z[:, 1:-1] + z[:, 2:]) > tol[:, 1:-1]
    bend_v = np.abs(z[:-2] - 2 * z[1:-1] + z[2:]) > tol[1:-1]
    edge[:, 1:-1] |= bend_u
    edge[1:-1] |= bend_v
    if frame.agent_mask is not None and config.use_agent_mask:
        edge |= dilate_mask(frame.agent_mask, config.agent_mask_dilate_px)
    _, labels = cv2.connectedComponents((~edge).astype(np.uint8), connectivity=4)
    return labels.astype(np.int32)


def _members(frames: Sequence[Frame], X0: np.ndarray, tracks: np.ndarray, visible: np.ndarray, covered: list,
             which: np.ndarray, tol: np.ndarray, K: np.ndarray, config: Any, R: np.ndarray, t: np.ndarray,
             static: _Evidence, raw_static_err: np.ndarray, seed_region: np.ndarray) -> np.ndarray:
    """``(N,) bool``: the seeds of ``which`` that lie on the object moving by ``(R, t)``.

    A seed is *explained* by the motion when few frames contradict it. It is *shown to move* when,
    in at least two frames and more often than the reverse, the evidence tells the motion from
    staying put: the depth supports the motion where it contradicts staying put, or the track
    follows the motion and left the seed. Flat, textureless faces give no such evidence where a
    translation keeps them on themselves; there the seed's surface region (:func:`surface_regions`)
    decides: a region whose shown movers outnumber its shown stayers moves, with every explained
    seed in it.
    """
    ev = _evidence(frames, X0, tracks, visible, covered, which, tol, K, config, R, t)
    sup, con = ev.counts()
    explained = which & (con <= 0.15 * (sup + con)) & (sup >= 3)
    with np.errstate(invalid='ignore'):
        moves = static.contra & ev.support
        stays = (static.support & ev.contra) | ((raw_static_err < 1.5) & (ev.track_err > 3.0) & ~static.occluded)
    n_move, n_stay = moves.sum(axis=0), stays.sum(axis=0)
    shown = explained & (n_move >= 2) & (n_move > n_stay)
    stayer = which & (n_stay >= 2) & (n_stay >= n_move)
    out = shown.copy()
    for r in np.unique(seed_region[shown]):
        if r == 0:
            continue
        in_r = seed_region == r
        if (shown & in_r).sum() > (stayer & in_r).sum():
            out |= explained & in_r & ~stayer
    return out


def _end_support(frames: Sequence[Frame], X0: np.ndarray, R: np.ndarray, t: np.ndarray, covered: list,
                 tol: np.ndarray, K: np.ndarray, config: Any) -> float:
    """Over the last tenth of the demo (3 frames at least), the share of an object's points with depth
    evidence (not covered, not behind something) that the depth supports where the motion puts them."""
    H = len(frames)
    ratios = []
    for f in range(max(1, H - max(3, H // 10)), H):
        P = X0 @ R[f].T + t[f]
        s, c, _ = depth_evidence(frames[f].depth, project(P, K), P[:, 2], covered[f], tolerance=tol,
                                 min_depth=config.min_depth_m, max_depth=config.max_depth_m)
        if (s | c).sum() >= MIN_MEMBERS:
            ratios.append(s.sum() / (s | c).sum())
    return float(np.mean(ratios)) if ratios else 0.0


def _dominant_motion(X: np.ndarray, ok: np.ndarray, candidates: np.ndarray, threshold: np.ndarray,
                     rng: np.random.Generator, *, hypotheses: int = 256, neighbours: int = 12) -> np.ndarray:
    """``(N,) bool``: the largest set of candidates that move with one rigid motion through the demo.

    RANSAC over whole tracks: a hypothesis is the motion of three nearby candidates (one drawn at
    random, two among its ``neighbours`` nearest in the first frame), fitted in every frame where
    the three are seen; a candidate agrees with it when it lies within ``threshold`` of where the
    motion puts it in at least 60% (and 3) of the frames both are seen in, and in at least 60% (and 2)
    of those where the motion moves it (by ``threshold`` or more). Hypotheses that do not move are
    skipped. The hypothesis most candidates agree with wins.
    """
    H, N = ok.shape
    idx = np.flatnonzero(candidates)
    n = len(idx)
    if n < MIN_MEMBERS:
        return np.zeros(N, bool)
    P0 = X[0, idx]
    d = np.linalg.norm(P0[:, None] - P0[None], axis=2)
    near = np.argsort(d, axis=1)[:, 1:neighbours + 1]
    first = rng.integers(0, n, hypotheses)
    others = np.stack([rng.choice(near.shape[1], 2, replace=False) for _ in range(hypotheses)])
    triples = np.stack([first, near[first, others[:, 0]], near[first, others[:, 1]]], axis=1)  # (h, 3)
    agree = np.zeros((hypotheses, n), int)
    both = np.zeros((hypotheses, n), int)
    agree_moved = np.zeros((hypotheses, n), int)
    both_moved = np.zeros((hypotheses, n), int)
    moved = np.zeros(hypotheses)
    thr = threshold[idx]
    okc = ok[:, idx]
    for f in range(1, H):
        valid = okc[f][triples].all(axis=1)
        if not valid.any():
            continue
        hv = np.flatnonzero(valid)
        A = P0[triples[hv]]
        B = X[f, idx][triples[hv]]
        R, t = kabsch_batch(A, B)
        moved[hv] = np.maximum(moved[hv], np.linalg.norm(np.einsum('bij,bkj->bki', R, A) + t[:, None] - A, axis=2).max(axis=1))
        seen = okc[f]
        if not seen.any():
            continue
        pred = np.einsum('bij,nj->bni', R, P0[seen]) + t[:, None]
        close = np.linalg.norm(pred - X[f, idx][seen][None], axis=2) < thr[seen][None]
        away = np.linalg.norm(pred - P0[seen][None], axis=2) >= thr[seen][None]  # the motion moves it here
        cells = np.ix_(hv, np.flatnonzero(seen))
        agree[cells] += close
        both[cells] += 1
        agree_moved[cells] += close & away
        both_moved[cells] += away
    members = (both >= 3) & (agree >= 0.6 * np.maximum(both, 1))
    # ... and in the frames where the motion moves it: a still point lies where a late motion puts it in every
    # frame before that motion starts, and the background next to a drawer would join the drawer's pull.
    members &= (both_moved >= 2) & (agree_moved >= 0.6 * np.maximum(both_moved, 1))
    score = members.sum(axis=1)
    score[moved < np.median(thr)] = 0  # a motion that does not move is the background's
    best = int(np.argmax(score))
    out = np.zeros(N, bool)
    if score[best] >= MIN_MEMBERS:
        out[idx[members[best]]] = True
    return out
