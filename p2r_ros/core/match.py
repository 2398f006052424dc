"""Demo-to-rollout point correspondence behind one small interface, chosen by name.

A matcher gets the demo's first frame with its kept points and the rollout's first frame, and
returns where each demo point lies in the rollout, with a confidence in [0, 1] that alignment
uses to reject outliers. Offline matchers here need nothing beyond OpenCV:

- ``ncc``: the whole object region as one template (normalized cross-correlation on intensity
  and gradient magnitude, over a few scales) locates the object, then each point is refined
  with a small patch search around that prediction;
- ``sift``: SIFT keypoints with Lowe's ratio test, and each point carried by a similarity
  transform fitted (RANSAC) to the matches around it.

Learned matchers (``descriptors``, trained here by ``p2r-train descriptors``; ``dinov2``, ``aliked``,
``disk``) live in :mod:`p2r_ros.backends` and import torch only when chosen.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import cv2
import numpy as np

from p2r_ros.core import cvthreads
from p2r_ros.core.registry import make_backend, names, register
from p2r_ros.errors import InputError


@dataclass
class MatchResult:
    """Matched points.

    Attributes:
        points: ``(n, 2) float32`` pixel ``(u, v)`` in the rollout's first frame.
        confidence: ``(n,) float32`` in [0, 1].
    """

    points: np.ndarray
    confidence: np.ndarray


class PointMatcher(Protocol):
    """Finds the demo's points in a rollout's first frame."""

    name: str

    def match(
        self,
        demo_rgb: np.ndarray,
        demo_points: np.ndarray,
        rollout_rgb: np.ndarray,
        *,
        demo_mask: np.ndarray | None = None,
        rollout_mask: np.ndarray | None = None,
    ) -> MatchResult:
        """``demo_rgb``/``rollout_rgb``: ``(H, W, 3) uint8``; ``demo_points``: ``(n, 2)`` pixels."""


def _features(rgb: np.ndarray) -> np.ndarray:
    """``(H, W, 2) float32``: gray and gradient magnitude, each scaled to zero mean, unit std."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    grad = np.sqrt(gx * gx + gy * gy)
    chans = []
    for c in (gray, grad):
        s = float(c.std())
        chans.append((c - float(c.mean())) / (s if s > 1e-6 else 1.0))
    return np.dstack(chans).astype(np.float32)


def _subpixel_peak(score: np.ndarray, y: int, x: int) -> tuple[float, float]:
    """Parabolic refinement of an argmax of a 2-D score map; returns ``(dx, dy)`` in [-0.5, 0.5]."""
    h, w = score.shape
    dx = dy = 0.0
    if 0 < x < w - 1:
        l, c, r = score[y, x - 1], score[y, x], score[y, x + 1]
        den = l - 2 * c + r
        if den < 0:
            dx = float(np.clip(0.5 * (l - r) / den, -0.5, 0.5))
    if 0 < y < h - 1:
        t, c, b = score[y - 1, x], score[y, x], score[y + 1, x]
        den = t - 2 * c + b
        if den < 0:
            dy = float(np.clip(0.5 * (t - b) / den, -0.5, 0.5))
    return dx, dy


class ContentCache:
    """The last few results of a function of an image, by the image's content and a key: a demo's first frame is
    the same for every episode scored against it. Thread-safe (the node prepares a new demo while its worker may
    be matching); the function runs outside the lock."""

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self._items: OrderedDict[tuple, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, rgb: np.ndarray, key: tuple, compute: Callable[[np.ndarray], Any]) -> Any:
        digest = hashlib.blake2b(np.ascontiguousarray(rgb).data, digest_size=16).digest()
        full = (rgb.shape, *key, digest)
        with self._lock:
            hit = self._items.get(full)
            if hit is not None:
                self._items.move_to_end(full)
                return hit
        hit = compute(rgb)
        with self._lock:
            self._items[full] = hit
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return hit

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)


class TemplateNCCMatcher:
    """Object-template NCC to locate the object, then per-point patch NCC refinement."""

    name = 'ncc'

    def __init__(self, *, patch_px: int, search_px: int, margin_px: int = 6,
                 scales: tuple[float, ...] = (0.8, 0.9, 1.0, 1.1, 1.25)) -> None:
        self.half = max(2, int(patch_px) // 2)
        self.search = int(search_px)
        self.margin = int(margin_px)
        self.scales = scales

    def match(self, demo_rgb, demo_points, rollout_rgb, *, demo_mask=None, rollout_mask=None):
        pts = _check_inputs(demo_rgb, demo_points, rollout_rgb)
        if len(pts) == 0:
            return MatchResult(pts.copy(), np.zeros(0, np.float32))
        fd, fr = _features(demo_rgb), _features(rollout_rgb)
        h, w = fd.shape[:2]
        x0, y0 = np.floor(pts.min(axis=0)).astype(int) - self.margin
        x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + self.margin + 1
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        best = (-2.0, 1.0, 0.0, 0.0)  # score, scale, tx, ty
        for s in self.scales:
            tpl = fd[y0:y1, x0:x1]
            if s != 1.0:
                tpl = cv2.resize(tpl, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
            th, tw = tpl.shape[:2]
            if th < 4 or tw < 4 or th > fr.shape[0] or tw > fr.shape[1]:
                continue
            res = cv2.matchTemplate(fr, tpl, cv2.TM_CCOEFF_NORMED)
            _, score, _, loc = cv2.minMaxLoc(res)
            if score > best[0]:
                dx, dy = _subpixel_peak(res, loc[1], loc[0])
                best = (float(score), s, loc[0] + dx - s * x0, loc[1] + dy - s * y0)
        g_score, scale, tx, ty = best
        if g_score <= -1.5:
            # Object region larger than the rollout image: fall back to identity.
            g_score, scale, tx, ty = 0.0, 1.0, 0.0, 0.0
        predicted = pts * scale + np.array([tx, ty], dtype=np.float32)
        out = predicted.astype(np.float32).copy()
        conf = np.full(len(pts), max(0.0, g_score) * 0.5, dtype=np.float32)
        hh = self.half
        r = self.search
        rh, rw = fr.shape[:2]
        for i, (p, q) in enumerate(zip(pts, predicted)):
            u, v = int(round(p[0])), int(round(p[1]))
            if u - hh < 0 or v - hh < 0 or u + hh + 1 > w or v + hh + 1 > h:
                continue
            tpl = fd[v - hh:v + hh + 1, u - hh:u + hh + 1]
            if float(tpl[..., 0].std()) < 0.05 and float(tpl[..., 1].std()) < 0.05:
                continue  # textureless patch: keep the object-level prediction
            if scale != 1.0:
                tpl = cv2.resize(tpl, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
            th, tw = tpl.shape[:2]
            qu, qv = int(round(q[0])), int(round(q[1]))
            sx0, sy0 = qu - tw // 2 - r, qv - th // 2 - r
            sx1, sy1 = sx0 + tw + 2 * r, sy0 + th + 2 * r
            if sx0 < 0 or sy0 < 0 or sx1 > rw or sy1 > rh:
                continue
            res = cv2.matchTemplate(fr[sy0:sy1, sx0:sx1], tpl, cv2.TM_CCOEFF_NORMED)
            _, score, _, loc = cv2.minMaxLoc(res)
            if score < 0.5:
                continue
            dx, dy = _subpixel_peak(res, loc[1], loc[0])
            out[i] = (sx0 + loc[0] + dx + (tw // 2), sy0 + loc[1] + dy + (th // 2))
            # A point's offset from its patch centre is scaled with the patch.
            out[i] += (p - np.array([u, v])) * scale
            conf[i] = float(np.clip(score, 0.0, 1.0))
        return MatchResult(out, conf)


class SiftMatcher:
    """SIFT + ratio test; each point follows a similarity fitted to the matches around it."""

    name = 'sift'

    def __init__(self, *, upscale_below_px: int, ratio: float = 0.8, neighbours: int = 12) -> None:
        self.ratio = ratio
        self.neighbours = neighbours
        self.upscale_below = upscale_below_px
        self._sift = cv2.SIFT_create()

    #: Features of recent demo frames, by content: every episode scored against a demo (in the node,
    #: or in a rescoring worker) detects only the rollout's frame. Shared by all instances of a process.
    _demo_cache = ContentCache()

    def prepare_demo(self, demo_rgb: np.ndarray) -> None:
        """Detect the demo frame's features now (they are cached), not at the first episode start."""
        self._detect_demo(demo_rgb)

    def _detect_demo(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, float]:
        return self._demo_cache.get(rgb, (self.upscale_below,), self._detect)

    def _detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, float]:
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        f = 1.0
        if max(gray.shape) < self.upscale_below:
            f = self.upscale_below / max(gray.shape)
            gray = cv2.resize(gray, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)
        with cvthreads.at_least():  # the one OpenCV call here that gains from threads
            kps, desc = self._sift.detectAndCompute(gray, None)
        xy = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2) / f
        return xy, desc, f

    def match(self, demo_rgb, demo_points, rollout_rgb, *, demo_mask=None, rollout_mask=None):
        pts = _check_inputs(demo_rgb, demo_points, rollout_rgb)
        xd, dd, _ = self._detect_demo(demo_rgb)
        xr, dr, _ = self._detect(rollout_rgb)
        conf = np.zeros(len(pts), np.float32)
        if dd is None or dr is None or len(xd) < 2 or len(xr) < 2:
            return MatchResult(pts.copy(), conf)
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dd, dr, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if len(good) < 3:
            return MatchResult(pts.copy(), conf)
        src = np.array([xd[m.queryIdx] for m in good], np.float32)
        dst = np.array([xr[m.trainIdx] for m in good], np.float32)
        out, conf = self.carry_points(pts, src, dst)
        return MatchResult(out, conf)

    def carry_points(self, pts: np.ndarray, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`carry_points` with this matcher's neighbourhood size."""
        return carry_points(pts, src, dst, neighbours=self.neighbours)


def carry_points(pts: np.ndarray, src: np.ndarray, dst: np.ndarray, *,
                 neighbours: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Move each point by a similarity fitted (RANSAC) to the ``neighbours`` matches ``src -> dst`` nearest to
    it, or by the global fit where the local one is poor. Returns points and confidences."""
    conf = np.zeros(len(pts), np.float32)
    global_m, ginl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    out = pts.copy()
    for i, p in enumerate(pts):
        d = np.linalg.norm(src - p, axis=1)
        idx = np.argsort(d)[:neighbours]
        m = None
        inl_ratio = 0.0
        if len(idx) >= 4:
            m, inl = cv2.estimateAffinePartial2D(src[idx], dst[idx], method=cv2.RANSAC, ransacReprojThreshold=2.0)
            if m is not None:
                inl_ratio = float(inl.mean())
        if m is None or inl_ratio < 0.5:
            m = global_m
            inl_ratio = float(ginl.mean()) * 0.5 if ginl is not None else 0.0
        if m is None:
            continue
        out[i] = m[:, :2] @ p + m[:, 2]
        conf[i] = inl_ratio
    return out.astype(np.float32), conf


def _check_inputs(demo_rgb: np.ndarray, demo_points: np.ndarray, rollout_rgb: np.ndarray) -> np.ndarray:
    for name, img in (('demo', demo_rgb), ('rollout', rollout_rgb)):
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            msg = f'{name} first frame must be an (H, W, 3) uint8 RGB image, got {getattr(img, "shape", None)}'
            raise InputError(msg)
    pts = np.asarray(demo_points, dtype=np.float32).reshape(-1, 2)
    if not np.isfinite(pts).all():
        msg = 'demo points contain NaN or inf; re-prepare the demo'
        raise InputError(msg)
    return pts


def _make_ncc(config: Any) -> PointMatcher:
    return TemplateNCCMatcher(patch_px=config.match_patch_px, search_px=config.match_search_px)


def _make_sift(config: Any) -> PointMatcher:
    return SiftMatcher(upscale_below_px=config.sift_upscale_px)


register('matcher', 'ncc', _make_ncc)
register('matcher', 'sift', _make_sift)


def matcher_names() -> tuple[str, ...]:
    """Every registered matcher (the core's and the plugins')."""
    return names('matcher')


def make_matcher(config: Any) -> PointMatcher:
    """A matcher named by ``config.matcher`` (:func:`matcher_names`)."""
    return make_backend('matcher', config.matcher, config)
