"""Point trackers behind one small interface, chosen by name.

A tracker is online: :meth:`PointTracker.start` gives it the first frame and the points to
follow, then each :meth:`PointTracker.step` takes one frame and returns the points' positions in
it. The default, :class:`LucasKanadeTracker`, is OpenCV's pyramidal Lucas-Kanade with a
forward-backward check; it runs on the CPU in well under a millisecond per frame at 128x128.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from p2r_ros.core import kernels
from p2r_ros.core.types import Frame
from p2r_ros.core.registry import make_backend, names, register
from p2r_ros.errors import InputError


@dataclass
class TrackStep:
    """Tracker output for one frame.

    Attributes:
        points: ``(n, 2) float32`` pixel ``(u, v)``; occluded points carry an estimate.
        visible: ``(n,) bool`` True where the tracker saw the point itself.
    """

    points: np.ndarray
    visible: np.ndarray


class PointTracker(Protocol):
    """Online point tracker: one frame in, the points' positions in that frame out."""

    name: str
    #: How many frames the reported positions lag behind the newest frame (0 for LK).
    latency_frames: int

    def start(self, frame: Frame, points: np.ndarray) -> None:
        """Begin tracking ``points`` ``(n, 2)`` pixels, given in ``frame``."""

    def step(self, frame: Frame) -> TrackStep:
        """Track into the next frame."""


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """``(H, W, 3) uint8`` RGB to ``(H, W) uint8`` gray."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def mask_at(mask: np.ndarray | None, points: np.ndarray) -> np.ndarray:
    """``(n,) bool``: is each ``(u, v)`` point on a True pixel of ``mask``? False without a mask."""
    n = len(points)
    if mask is None or n == 0:
        return np.zeros(n, dtype=bool)
    h, w = mask.shape
    finite = np.isfinite(points).all(axis=1)
    u = np.clip(np.rint(np.where(finite, points[:, 0], 0)).astype(int), 0, w - 1)
    v = np.clip(np.rint(np.where(finite, points[:, 1], 0)).astype(int), 0, h - 1)
    return mask[v, u] & finite


def dilate_mask(mask: np.ndarray | None, pixels: int) -> np.ndarray | None:
    """Grow a bool mask by ``pixels``; ``None`` passes through."""
    if mask is None or pixels <= 0:
        return mask
    k = 2 * pixels + 1
    return cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0


def propagate_hidden(
    prev: np.ndarray, new: np.ndarray, visible: np.ndarray, anchor: np.ndarray,
    velocity: np.ndarray | None = None, k: int = 6, sigma_px: float = 1.5,
    anchor_d2: np.ndarray | None = None,
) -> np.ndarray:
    """Move hidden points with the motion of visible neighbours that moved like them.

    Args:
        prev: ``(n, 2)`` positions in the previous frame.
        new: ``(n, 2)`` tracker positions in this frame (trusted where ``visible``).
        visible: ``(n,) bool``.
        anchor: ``(n, 2)`` positions in which neighbourhood is measured (the first frame's layout,
            so that neighbours stay those on the same part of the object).
        velocity: ``(n, 2)`` each point's displacement in the previous step, or None. Neighbours
            whose previous displacement differs from the hidden point's (a static background
            point next to a moving object) get little weight.
        anchor_d2: ``(n, n)`` squared distances between the anchors (:func:`anchor_distances`), or
            None to compute those needed here.

    Returns:
        ``(n, 2)``: ``new`` where visible, else ``prev`` plus the neighbours' weighted
        displacement (``prev`` unchanged when nothing is visible).
    """
    out = new.copy()
    hidden = ~visible
    if not hidden.any():
        return out
    vis_idx = np.flatnonzero(visible)
    if len(vis_idx) == 0:
        out[hidden] = prev[hidden]
        return out
    hid_idx = np.flatnonzero(hidden)
    disp = new[vis_idx] - prev[vis_idx]
    if anchor_d2 is not None:
        d2 = anchor_d2[hid_idx[:, None], vis_idx]
    else:
        d2 = ((anchor[hid_idx][:, None, :] - anchor[vis_idx][None, :, :]) ** 2).sum(-1)
    kk = min(k, len(vis_idx))
    nearest = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
    weights = 1.0 / (np.take_along_axis(d2, nearest, axis=1) + 1.0)
    if velocity is not None:
        dv = velocity[vis_idx][nearest] - velocity[hid_idx][:, None, :]
        weights = weights * np.exp(-(dv ** 2).sum(-1) / (2 * sigma_px ** 2)) + 1e-12
    weights /= weights.sum(axis=1, keepdims=True)
    out[hid_idx] = prev[hid_idx] + (disp[nearest] * weights[..., None]).sum(axis=1)
    return out


def anchor_distances(anchor: np.ndarray) -> np.ndarray:
    """``(n, n)`` squared distances between ``(n, 2)`` points, as :func:`propagate_hidden` computes them."""
    return ((anchor[:, None, :] - anchor[None, :, :]) ** 2).sum(-1)


class LucasKanadeTracker:
    """Pyramidal Lucas-Kanade with a forward-backward check (OpenCV), online and CPU-only.

    A point is visible when both directions converge, the round trip returns within
    ``fb_threshold_px``, it stays inside the image, and (when the frame carries an agent mask)
    it is not on the agent. Hidden points follow their visible neighbours
    (:func:`propagate_hidden`) and are picked up again by Lucas-Kanade once they are clear.
    """

    name = 'lk'
    latency_frames = 0

    def __init__(
        self,
        *,
        window_px: int,
        levels: int,
        fb_threshold_px: float,
        agent_mask_dilate_px: int,
        use_agent_mask: bool,
        appearance_threshold: float = 0.5,
        max_agent_share: float = 0.25,
    ) -> None:
        self.window = (int(window_px), int(window_px))
        self.levels = int(levels)
        self.fb_threshold = float(fb_threshold_px)
        self.mask_dilate = int(agent_mask_dilate_px)
        self.use_agent_mask = use_agent_mask
        #: With masks, a point whose LK window is more than this share agent is hidden (it would be
        #: dragged); above 1, only a point on the agent is.
        self.max_agent_share = float(max_agent_share)
        self.criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        self.appearance_patch = 9
        self.appearance_threshold = float(appearance_threshold)
        self._prev_rgb: np.ndarray | None = None
        self._points: np.ndarray | None = None
        self._anchor: np.ndarray | None = None
        self._ref: np.ndarray | None = None
        self._velocity: np.ndarray | None = None
        self._anchor_d2: np.ndarray | None = None
        self._gray: tuple[tuple[int, int, int, int], np.ndarray] | None = None  # last frame's window, gray

    #: Up to this many points, the anchors' distances are computed once per episode (n^2 floats).
    max_points_for_anchor_table = 1024

    def start(self, frame: Frame, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float32).reshape(-1, 2)
        self._prev_rgb = frame.rgb
        self._points = pts.copy()
        self._anchor = pts.copy()
        self._anchor_d2 = anchor_distances(pts) if len(pts) <= self.max_points_for_anchor_table else None
        self._gray = None
        self._velocity = np.zeros_like(pts)
        ref = _patches(frame.rgb, pts, self.appearance_patch)
        # NCC of nearly flat patches is noise: check appearance only where there is texture.
        self._textured = ref.reshape(len(pts), -1).std(axis=1) > 6.0
        self._ref, self._ref_norm = _centred(ref)

    def roi(self, points: np.ndarray, w: int, h: int) -> tuple[int, int, int, int]:
        """``(x0, y0, x1, y1)``: the image region Lucas-Kanade needs to track ``points``.

        The points' bounding box grown by ``(window + 8) * 2**levels`` px (the pyramid's reach at
        its coarsest level, plus its smoothing kernels), with the corner on a multiple of
        ``2**levels`` so that the crop's pyramid samples the same pixels as the full image's.
        """
        scale = 1 << self.levels
        return kernels.window(np.ascontiguousarray(points, np.float32), (max(self.window) + 8) * scale, scale,
                              int(w), int(h))

    def correct(self, which: np.ndarray, points: np.ndarray) -> None:
        """Move the points ``which`` (indices) to ``points`` ``(k, 2)`` pixels in the frame last stepped
        into: the next step tracks them from there (a rigid filter's estimate where they were lost)."""
        if self._points is None or len(which) == 0:
            return
        self._points[which] = points
        self._velocity[which] = 0.0

    def step(self, frame: Frame) -> TrackStep:
        if self._prev_rgb is None or self._points is None or self._anchor is None:
            msg = 'tracker stepped before start(); call start(first_frame, points) first'
            raise InputError(msg)
        rgb, prev_rgb = frame.rgb, self._prev_rgb
        if rgb.shape != prev_rgb.shape:
            msg = (f'frame size changed from {prev_rgb.shape[1]}x{prev_rgb.shape[0]} to '
                   f'{rgb.shape[1]}x{rgb.shape[0]} px during tracking; end the episode and start a new one')
            raise InputError(msg)
        prev = self._points
        self._prev_rgb = rgb
        if len(prev) == 0:
            return TrackStep(prev.copy(), np.zeros(0, dtype=bool))
        h, w = rgb.shape[:2]
        # Lucas-Kanade sees only a window around the points (with a margin wider than anything the
        # pyramid can reach), so that the cost follows the object's size, not the camera's; only
        # that window is converted to gray.
        x0, y0, x1, y1 = self.roi(prev, w, h)
        off = np.array([x0, y0], np.float32)
        window = (x0, y0, x1, y1)
        if self._gray is not None and self._gray[0] == window:
            a = self._gray[1]  # the previous frame's window, converted in the previous step
        else:
            a = to_gray(prev_rgb[y0:y1, x0:x1])
        b = to_gray(rgb[y0:y1, x0:x1])
        self._gray = (window, b)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(
            a, b, (prev - off).reshape(-1, 1, 2), None, winSize=self.window, maxLevel=self.levels,
            criteria=self.criteria)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(
            b, a, p1, None, winSize=self.window, maxLevel=self.levels, criteria=self.criteria)
        new, visible = kernels.lk_verdict(prev, p1, p0r, st1, st2, x0, y0, w, h, self.fb_threshold)
        # Drift check: a point dragged off its surface (by an object edge or the agent) no longer
        # looks like it did in the first frame.
        idx = np.flatnonzero(visible & self._textured)
        if idx.size:
            kernels.hide_drifted(visible, idx, self._ref, self._ref_norm,
                                 _patches(rgb, new[idx], self.appearance_patch), self.appearance_threshold)
        if self.use_agent_mask and frame.agent_mask is not None:
            # A point on the agent, or whose LK window is largely agent (it would be dragged), is hidden.
            mask = dilate_mask(frame.agent_mask, self.mask_dilate)
            share = cv2.blur(mask.astype(np.float32), self.window)
            visible &= ~mask_at(mask, new) & (sample_image(share, new) < self.max_agent_share)
        new = np.where(np.isfinite(new), new, prev)
        out = propagate_hidden(prev, new, visible, self._anchor, self._velocity,
                               anchor_d2=self._anchor_d2).astype(np.float32)
        np.minimum(np.maximum(out, 0.0, out=out), np.array([w - 1, h - 1], np.float32), out=out)
        self._velocity = out - prev
        self._points = out
        return TrackStep(out.copy(), visible)


def sample_image(img: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Nearest-pixel values of ``img`` at ``(u, v)`` points (clipped to the image)."""
    h, w = img.shape[:2]
    u = np.clip(np.rint(points[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(points[:, 1]).astype(int), 0, h - 1)
    return img[v, u]


@functools.lru_cache(maxsize=8)
def _patch_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """``(1, size, size)`` column and row offsets of a patch centred on its point."""
    offs = np.arange(size, dtype=np.float32) - (size - 1) / 2
    return np.broadcast_to(offs[None, None, :], (1, size, size)), np.broadcast_to(offs[None, :, None], (1, size, size))


def _patches(image: np.ndarray, points: np.ndarray, size: int) -> np.ndarray:
    """``(n, size, size) float32`` bilinear gray patches of ``image`` centred on ``points`` (one remap call).

    ``image`` is gray ``(H, W)`` or RGB ``(H, W, 3)``; only the region the patches read is converted
    (a large image costs more than the patches).
    """
    n = len(points)
    if n == 0:
        return np.zeros((0, size, size), np.float32)
    gx, gy = _patch_grid(size)
    pts = np.asarray(points, np.float32)
    h, w = image.shape[:2]
    reach = size // 2 + 2
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if np.isfinite(lo).all() and np.isfinite(hi).all():
        x0, y0 = min(max(0, int(np.floor(lo[0])) - reach), w - 1), min(max(0, int(np.floor(lo[1])) - reach), h - 1)
        x1 = max(min(w, int(np.ceil(hi[0])) + reach + 1), x0 + 1)
        y1 = max(min(h, int(np.ceil(hi[1])) + reach + 1), y0 + 1)
    else:
        x0, y0, x1, y1 = 0, 0, w, h
    region = image[y0:y1, x0:x1]
    if region.ndim == 3:
        region = to_gray(region)
    region = region.astype(np.float32)
    # OpenCV's remap takes maps of at most SHRT_MAX rows: a few thousand patches per call.
    step = max(1, REMAP_MAX_ROWS // size)
    out = np.empty((n, size, size), np.float32)
    for i in range(0, n, step):
        p = pts[i:i + step]
        map_x = (p[:, 0, None, None] - np.float32(x0) + gx).reshape(len(p) * size, size)
        map_y = (p[:, 1, None, None] - np.float32(y0) + gy).reshape(len(p) * size, size)
        out[i:i + step] = cv2.remap(region, map_x, map_y, cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE).reshape(len(p), size, size)
    return out


#: The most rows one ``cv2.remap`` call takes (OpenCV's SHRT_MAX), less a margin.
REMAP_MAX_ROWS = 32000


def _centred(patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Patches as mean-free rows ``(n, k)`` and their norms ``(n,)``."""
    a = patches.reshape(len(patches), -1)
    a = a - a.mean(axis=1, keepdims=True)
    return a, np.sqrt((a * a).sum(axis=1))


def _make_lk(config: Any, **overrides: Any) -> PointTracker:
    """The configured LK tracker; ``overrides`` replace its constructor's arguments (the demo's tracker
    hides the agent with the demo's masks, :func:`p2r_ros.core.demo._demo_tracker`)."""
    args = {'window_px': config.lk_window_px, 'levels': config.lk_levels,
            'fb_threshold_px': config.lk_fb_threshold_px, 'agent_mask_dilate_px': config.agent_mask_dilate_px,
            'use_agent_mask': config.agent_occlusion}
    return LucasKanadeTracker(**{**args, **overrides})


register('tracker', 'lk', _make_lk)


class DepthOcclusionGate:
    """Hides a point when something comes in front of it, and holds it where it was (any tracker, RGB-D frames).

    A 2-D tracker cannot tell an arm passing over a background point from the point moving: Lucas-Kanade
    follows the arm's texture and drags the point along. Depth can. Each point keeps the depth it was last
    seen at; when the tracker's new position lies on a surface nearer the camera by more than
    ``tolerance_m`` (plus ``tolerance_fraction`` of that depth), the point is covered (or the tracker jumped
    onto the occluder): it is reported hidden, it stays at its last position, and the tracker is put back
    there (``correct``). It is seen again once the tracker finds it on a surface at its depth. (Moving a
    covered point with its visible neighbours instead, as :func:`propagate_hidden` does, measured worse on
    ``bags/``: the neighbours next to an occluder's edge are pushed along by it; docs/benchmark_findings.md.)
    Where a covered point is on an object that moves, the rigid filter of the rollout (``rigid_filter``)
    puts it back on its object's motion. A moving
    object's own depth changes a little from frame to frame, an occluder's by centimetres at once. Frames
    without depth, and points where the depth has no valid value, pass through unchanged.
    """

    def __init__(self, inner: PointTracker, *, tolerance_m: float, tolerance_fraction: float,
                 min_depth: float, max_depth: float) -> None:
        self.inner = inner
        self.name = inner.name
        self.latency_frames = getattr(inner, 'latency_frames', 0)
        self.tolerance_m = float(tolerance_m)
        self.tolerance_fraction = float(tolerance_fraction)
        self.depth_range = (float(min_depth), float(max_depth))
        self._pos: np.ndarray | None = None
        self._ref: np.ndarray | None = None

    def _depth(self, frame: Frame, points: np.ndarray) -> np.ndarray:
        from p2r_ros.core.geometry import sample_depth

        if frame.depth is None or len(points) == 0:
            return np.full(len(points), np.nan)
        return sample_depth(frame.depth, points, min_depth=self.depth_range[0], max_depth=self.depth_range[1],
                            radius=1)

    def start(self, frame: Frame, points: np.ndarray) -> None:
        self.inner.start(frame, points)
        self._pos = np.asarray(points, np.float32).reshape(-1, 2).copy()
        self._ref = self._depth(frame, self._pos)

    def correct(self, which: np.ndarray, points: np.ndarray) -> None:
        if self._pos is None or len(which) == 0:
            return
        self._pos[which] = points
        self.inner.correct(which, points)

    def step(self, frame: Frame) -> TrackStep:
        if self._pos is None or self._ref is None:
            raise InputError('tracker stepped before start(); call start(first_frame, points) first')
        s = self.inner.step(frame)
        if frame.depth is None or len(s.points) == 0:
            self._pos = s.points.copy()
            return s
        d = self._depth(frame, s.points)
        known = np.isfinite(d) & np.isfinite(self._ref)
        nearer = known & (d < self._ref - (self.tolerance_m + self.tolerance_fraction * self._ref))
        points = np.where(nearer[:, None], self._pos, s.points).astype(np.float32)
        visible = s.visible & ~nearer
        # A point is seen again where the tracker sees it at its depth; its depth follows it where it is seen.
        seen = visible & np.isfinite(d)
        self._ref = np.where(seen, d, self._ref)
        idx = np.flatnonzero(nearer)
        if idx.size:
            self.inner.correct(idx, points[idx])
        self._pos = points
        return TrackStep(points.copy(), visible)


def gate_by_depth(tracker: PointTracker, config: Any) -> PointTracker:
    """``tracker`` behind a :class:`DepthOcclusionGate` when ``config.depth_occlusion`` is on, else itself. A tracker
    that cannot be put back on a point (no ``correct``: cotracker, whose chunks lag the frames) is not gated."""
    if not getattr(config, 'depth_occlusion', False) or not hasattr(tracker, 'correct'):
        return tracker
    return DepthOcclusionGate(tracker, tolerance_m=config.depth_occlusion_m,
                              tolerance_fraction=config.depth_occlusion_fraction,
                              min_depth=config.min_depth_m, max_depth=config.max_depth_m)


def tracker_names() -> tuple[str, ...]:
    """Every registered tracker (the core's and the plugins')."""
    return names('tracker')


def make_tracker(config: Any) -> PointTracker:
    """A new tracker named by ``config.tracker`` (:func:`tracker_names`), behind the depth gate where it is on
    (:func:`gate_by_depth`)."""
    return gate_by_depth(make_backend('tracker', config.tracker, config), config)


def track_sequence(
    tracker: PointTracker, frames: list[Frame], points: np.ndarray, *, with_3d: bool = False
) -> tuple[np.ndarray, ...]:
    """Track ``points`` from ``frames[0]`` through all frames.

    Returns:
        ``(T, n, 2) float32`` pixels and ``(T, n) bool`` visibility (frame 0 is the seed, visible); with
        ``with_3d``, also ``(T, n, 3)`` camera-frame metres where the tracker reports them (``points_3d``: an
        :class:`~p2r_ros.core.objtrack.ObjectTracker`'s objects), NaN elsewhere.
    """
    pts = np.asarray(points, dtype=np.float32)
    tracker.start(frames[0], pts)
    out = [pts.copy()]
    vis = [np.ones(len(pts), dtype=bool)]
    out_3d = [_points_3d(tracker, len(pts))] if with_3d else []
    if frames[0].agent_mask is not None:
        vis[0] = ~mask_at(frames[0].agent_mask, pts)
    for frame in frames[1:]:
        step = tracker.step(frame)
        out.append(step.points)
        vis.append(step.visible)
        if with_3d:
            out_3d.append(_points_3d(tracker, len(pts)))
    flush = getattr(tracker, 'flush', None)
    if callable(flush):
        final = flush()
        if final is not None:
            out_arr, vis_arr = final
            if with_3d:
                return out_arr, vis_arr, np.full(out_arr.shape[:2] + (3,), np.nan)
            return out_arr, vis_arr
    if with_3d:
        return np.stack(out), np.stack(vis), np.stack(out_3d)
    return np.stack(out), np.stack(vis)


def _points_3d(tracker: PointTracker, n: int) -> np.ndarray:
    p = getattr(tracker, 'points_3d', None)
    return np.full((n, 3), np.nan) if p is None else np.asarray(p, np.float64).copy()
