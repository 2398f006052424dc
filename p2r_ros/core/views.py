"""Calibrated cameras: the demo seen from the rollout's camera.

A robot cell knows where its cameras are. When the demo and the rollout were filmed by cameras of
known pose (each camera's optical frame in one shared world frame: ``world = R @ optical + t``,
as a 4x4 ``camera_pose``), the demo can be moved into the rollout's view before matching:

- its kept points' 3-D tracks are carried into the rollout camera's optical frame, and their 2-D
  tracks are those points projected with the rollout's intrinsics;
- its first frame (and agent mask) is re-rendered from the rollout camera with the demo's first
  depth (a z-buffered splat), so that the same-view matchers compare like with like.

The episode is then scored as if the demo had been filmed from the rollout's camera. This needs the
demo's depth (its 3-D tracks and first depth frame) and both poses; the rollout needs only its RGB,
intrinsics and pose (:func:`demo_in_view`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Sequence

import cv2
import numpy as np

from p2r_ros.core.geometry import fill_nan_over_time, project_points, quat_to_matrix, unproject
from p2r_ros.core.types import DemoTracks
from p2r_ros.errors import InputError

#: Poses closer than this (metres, and radians of rotation) are one camera: the demo is used as it is.
SAME_POSE_M = 1e-3
SAME_POSE_RAD = 2e-3


def pose_matrix(translation: Sequence[float], quaternion: Sequence[float]) -> np.ndarray:
    """``(4, 4)`` pose from a translation ``(x, y, z)`` and a quaternion ``(x, y, z, w)`` (ROS order)."""
    q = np.asarray(quaternion, np.float64)
    t = np.asarray(translation, np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.isfinite(q).all() and np.isfinite(t).all()):
        msg = f'a camera pose needs a finite translation (x, y, z) and quaternion (x, y, z, w), got {t} and {q}'
        raise InputError(msg)
    if not 0.5 < float(np.linalg.norm(q)) < 2.0:
        msg = f'the camera pose quaternion {q.tolist()} is not a rotation (its norm is {np.linalg.norm(q):.3g}, not 1)'
        raise InputError(msg)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)
    T[:3, 3] = t
    return T


def transform_matrix(transform: Any) -> np.ndarray:
    """``(4, 4)`` of a ``geometry_msgs/Transform``-like object (``translation``, ``rotation``), checked as
    :func:`pose_matrix` checks."""
    t, q = transform.translation, transform.rotation
    return pose_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))


def check_pose(pose: np.ndarray, what: str) -> np.ndarray:
    """``pose`` as a ``(4, 4) float64`` rigid transform; :class:`InputError` naming ``what`` otherwise."""
    T = np.asarray(pose, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        msg = f'{what} must be a finite 4x4 matrix, got shape {T.shape}'
        raise InputError(msg)
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0 or np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-9:
        msg = f'{what} is not a rigid transform (its rotation is not orthonormal, or its last row is not 0 0 0 1)'
        raise InputError(msg)
    return T


def resolve_frame(transforms: Sequence[tuple[str, str, np.ndarray]], frame: str) -> tuple[str, np.ndarray] | None:
    """The pose of ``frame`` in the root of its TF tree: ``(root, (4, 4))``, or None when no transform names it.

    ``transforms``: ``(parent, child, parent_T_child)`` edges (as in ``/tf_static``), composed up to the root.
    """
    parent_of = {child.lstrip('/'): (parent.lstrip('/'), T) for parent, child, T in transforms}
    T = np.eye(4)
    node = frame.lstrip('/')
    seen = {node}
    if node not in parent_of:
        return None
    while node in parent_of:
        parent, M = parent_of[node]
        T = M @ T
        if parent in seen:
            msg = f'the TF tree has a loop through {parent}'
            raise InputError(msg)
        seen.add(parent)
        node = parent
    return node, T


def camera_change(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """How far apart two camera poses are: the rotation between them (radians) and the distance of their
    centres (metres)."""
    d = np.linalg.inv(a) @ b
    angle = np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0))
    return float(angle), float(np.linalg.norm(d[:3, 3]))


def same_pose(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two camera poses are one camera (within :data:`SAME_POSE_M` and :data:`SAME_POSE_RAD`)."""
    angle, distance = camera_change(a, b)
    return distance < SAME_POSE_M and angle < SAME_POSE_RAD


def splat(rgb: np.ndarray, depth: np.ndarray, K_from: np.ndarray, to_from: np.ndarray, K_to: np.ndarray,
          size: tuple[int, int], *, min_depth: float, max_depth: float,
          extra: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Re-render ``rgb`` (with its ``depth``) from another camera: ``to_from`` carries points of this camera's
    optical frame into the other's, of intrinsics ``K_to`` and ``size`` ``(h, w)``. The nearest surface wins
    each pixel; gaps between splats are filled from their neighbours, and what this camera never saw is one
    flat colour. Returns the image, ``extra`` (an ``(H, W)``
    per-pixel layer such as an agent mask) rendered alike, and the fraction of the new image covered."""
    h, w = size
    vv, uu = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    z = depth.ravel().astype(np.float64)
    ok = np.isfinite(z) & (z >= min_depth) & (z <= max_depth) & (z > 0)
    pts = np.stack([uu.ravel()[ok], vv.ravel()[ok]], axis=1).astype(np.float64)
    X = unproject(pts, z[ok], K_from) @ to_from[:3, :3].T + to_from[:3, 3]
    uv = project_points(X, K_to)
    ui, vi = np.round(uv[:, 0]), np.round(uv[:, 1])
    inside = np.isfinite(ui) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    src = np.flatnonzero(ok)[inside]
    target = (vi[inside] * w + ui[inside]).astype(np.int64)
    # Far first: the nearest surface is written last.
    order = np.argsort(-X[inside, 2].astype(np.float32), kind='stable')
    flat = np.zeros((h * w, 3), np.uint8)
    covered = np.zeros(h * w, bool)
    flat[target[order]] = rgb.reshape(-1, 3)[src[order]]
    covered[target[order]] = True
    layer = None
    if extra is not None:
        lf = np.zeros(h * w, extra.dtype)
        lf[target[order]] = extra.ravel()[src[order]]
        layer = lf.reshape(h, w)
    image = flat.reshape(h, w, 3)
    covered_img = covered.reshape(h, w)
    # Magnified surfaces leave gaps of a pixel or two between splats: they are filled from their neighbours.
    # What the demo's camera never saw stays one flat colour, so that a matcher finds no features there.
    gaps = cv2.morphologyEx(covered_img.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
    gaps &= ~covered_img
    if gaps.any():  # each gap takes the mean of the rendered pixels of its 5 x 5 neighbourhood
        weight = cv2.blur(covered_img.astype(np.float32), (5, 5))
        mean = cv2.blur(image.astype(np.float32) * covered_img[..., None], (5, 5)) / np.maximum(weight, 1e-6)[..., None]
        image = np.where(gaps[..., None], np.clip(mean + 0.5, 0, 255).astype(np.uint8), image)
    unseen = ~(covered_img | gaps)
    if unseen.any() and covered_img.any():
        image[unseen] = image[covered_img].mean(axis=0).astype(np.uint8)
    if layer is not None and gaps.any():
        grown = cv2.dilate(layer.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(layer.dtype)
        layer = np.where(gaps, grown, layer)
    return image, layer, float(covered.mean())


def demo_in_view(demo: DemoTracks, rollout_pose: np.ndarray, K: np.ndarray, size: tuple[int, int], *,
                 min_depth: float, max_depth: float) -> DemoTracks:
    """The demo as the camera at ``rollout_pose`` (intrinsics ``K``, image ``size`` ``(h, w)``) would have seen it.

    Needs ``demo.camera_pose``, ``demo.tracks_3d`` and ``demo.first_depth`` (a demo prepared from RGB-D frames
    with a camera pose); :class:`InputError` says which is missing. Points whose 3-D track is unknown in every
    frame, or that fall behind the rollout's camera, are dropped.
    """
    missing = [name for name, v in (('a camera pose', demo.camera_pose), ('3-D tracks', demo.tracks_3d),
                                    ('a first depth frame', demo.first_depth), ('intrinsics', demo.K)) if v is None]
    if missing:
        msg = (f'the demo has no {" or ".join(missing)}, so it cannot be moved into the rollout camera\'s view; '
               'prepare it again from a bag with depth, camera_info and /tf_static (or a camera_pose), or set '
               'view_warp off')
        raise InputError(msg)
    r_T_d = np.linalg.inv(check_pose(rollout_pose, 'the rollout camera pose')) @ check_pose(demo.camera_pose,
                                                                                           'the demo camera pose')
    K = np.asarray(K, np.float64)
    t3 = fill_nan_over_time(demo.tracks_3d.astype(np.float64))
    t3 = t3 @ r_T_d[:3, :3].T + r_T_d[:3, 3]
    H, n = t3.shape[:2]
    t2 = project_points(t3.reshape(-1, 3), K).reshape(H, n, 2)
    keep = np.isfinite(t2).all(axis=(0, 2))
    if keep.sum() == 0:
        msg = 'no demo point is in front of the rollout camera: check the two camera poses (and their frames)'
        raise InputError(msg)
    rgb, mask, covered = splat(demo.first_rgb, demo.first_depth, demo.K, r_T_d, K, size, min_depth=min_depth,
                               max_depth=max_depth, extra=demo.first_agent_mask)
    metadata = dict(demo.metadata)
    metadata['view'] = {'rollout_T_demo': r_T_d.round(6).tolist(), 'covered': round(covered, 4),
                        'dropped_points': int((~keep).sum())}
    return replace(demo, tracks_2d=t2[:, keep].astype(np.float32), tracks_3d=t3[:, keep].astype(np.float32),
                   visible=demo.visible[:, keep], groups=None if demo.groups is None else demo.groups[keep],
                   first_rgb=rgb, first_agent_mask=None if mask is None else mask.astype(bool),
                   first_depth=None, K=K, camera_pose=np.asarray(rollout_pose, np.float64), metadata=metadata)


def correspondence(depth_a: np.ndarray, K_a: np.ndarray, pose_a: np.ndarray, depth_b: np.ndarray,
                   K_b: np.ndarray, pose_b: np.ndarray, *, tolerance_m: float = 0.01,
                   min_depth: float = 0.05, max_depth: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """True pixel correspondences between two calibrated RGB-D views of one instant.

    Each pixel of view a with depth is lifted to the world (``pose_a``: camera a's optical frame in the world)
    and projected into view b; it has a counterpart there when it lands inside the image, in front of the camera,
    and view b's depth at that pixel agrees within ``tolerance_m`` (otherwise something else hides it from b).
    Returns ``(H, W, 2) float32`` the ``(u, v)`` in b of every pixel of a (NaN where none) and its ``(H, W) bool``
    validity."""
    h, w = depth_a.shape
    hb, wb = depth_b.shape
    vv, uu = np.mgrid[0:h, 0:w]
    z = np.asarray(depth_a, np.float64).ravel()
    ok = np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    pts = np.stack([uu.ravel()[ok], vv.ravel()[ok]], axis=1).astype(np.float64)
    b_T_a = np.linalg.inv(check_pose(pose_b, 'camera b\'s pose')) @ check_pose(pose_a, 'camera a\'s pose')
    X = unproject(pts, z[ok], np.asarray(K_a, np.float64)) @ b_T_a[:3, :3].T + b_T_a[:3, 3]
    uv = project_points(X, np.asarray(K_b, np.float64))
    out = np.full((h * w, 2), np.nan, np.float32)
    valid = np.zeros(h * w, bool)
    ui, vi = np.round(uv[:, 0]), np.round(uv[:, 1])
    inside = np.isfinite(ui) & (ui >= 0) & (ui < wb) & (vi >= 0) & (vi < hb) & (X[:, 2] > 0)
    zb = np.full(len(X), np.nan)
    zb[inside] = np.asarray(depth_b, np.float64)[vi[inside].astype(int), ui[inside].astype(int)]
    seen = inside & np.isfinite(zb) & (np.abs(zb - X[:, 2]) < tolerance_m)
    idx = np.flatnonzero(ok)[seen]
    out[idx] = uv[seen]
    valid[idx] = True
    return out.reshape(h, w, 2), valid.reshape(h, w)
