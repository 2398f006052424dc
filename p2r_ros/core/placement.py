"""Where each demo object lies in a rollout's first frame: found by its appearance, fitted to the depth.

A matcher carries each demo point by the features around it. On a plain object (a window's sash at 128 px)
the features around it lie on the table and the walls, which do not move with the object from one scene to
the next, so all of its points are carried by the background's motion: on tier A's window they landed more
than 2 px off in 14 of 20 rollouts, up to 14 px (docs/benchmark_findings.md). The demo's selection knows which
points lie on one rigid object, and an RGB-D demo sees that object's surface. So, per object:

1. its surface near its points in the demo's first frame is a model (points, normals) and a template (the
   colours of those pixels);
2. the template is searched for over the whole rollout frame (masked squared difference), which finds the
   object wherever it was moved to, whatever the features around it (a translation in the image; the fit to the
   depth then takes up a small turn);
3. the model is fitted to the rollout's depth by point-to-plane ICP (:func:`p2r_ros.core.objtrack.fit_pose`)
   from three starts: where the template was found, where the matches put it (their median step), and the
   matches' robust rigid fit; the fit that explains most of the model wins, among those that explain at least
   :data:`MIN_SCORE_SHARE` of it and whose colours agree with the demo's (:data:`MAX_COLOUR_DIFFERENCE`);
4. every point of the object is put where that pose puts it.

At the start, the object is rigid as a whole with what it is mounted on (a closed door with its frame), so the
model may take in more around the points than the tracker's (``object_placement_radius``).
"""

from __future__ import annotations

import concurrent.futures

import cv2
import numpy as np

from p2r_ros.core.geometry import lift_points, project_points
from p2r_ros.core.objtrack import FINE_TOLERANCE_M, fit_pose, in_image, region_near, surface_model
from p2r_ros.core.rigid import ransac_rigid

#: The chosen fit must pair at least this share of the model with the rollout's surface (less what it sees
#: through), or the object is left where the matches put it.
MIN_SCORE_SHARE = 0.5
#: ... and its colours must agree with the demo's where the pose puts them: their median difference (0-255, the
#: mean over channels) at most this. A plain face fits any plane in the depth (a drawer's front the cabinet's);
#: its colours tell it from them. It assumes the demo's lighting.
MAX_COLOUR_DIFFERENCE = 32.0
#: The template search runs on frames scaled to at most this many pixels on their longer side (the fit to
#: the depth then gives the sub-pixel pose).
SEARCH_SIZE_PX = 256
#: An episode start's template searches and fits run on this many threads.
FIT_THREADS = 2
_POOL: concurrent.futures.ThreadPoolExecutor | None = None


def _colour_difference(colours: np.ndarray, X: np.ndarray, rgb: np.ndarray, K: np.ndarray) -> float:
    """The median difference (mean over channels, 0-255) between the model's demo colours ``colours`` and the
    rollout's where the pose puts the model (``X``, camera frame); inf where none of it falls in the image."""
    uv = project_points(X, K)
    inside = in_image(uv, *rgb.shape[:2])
    if not inside.any():
        return float('inf')
    u, v = np.rint(uv[inside]).astype(int).T
    return float(np.median(np.abs(rgb[v, u].astype(np.float32) - colours[inside]).mean(axis=1)))


class _Template:
    """An object's colours in the demo's first frame, to be searched for in a rollout frame (masked squared
    difference), at the scale that frame's search runs at (each scale built once)."""

    def __init__(self, demo_rgb: np.ndarray, region: np.ndarray) -> None:
        ys, xs = np.nonzero(region)
        self.y0, y1, self.x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        self._full = (demo_rgb[self.y0:y1, self.x0:x1], region[self.y0:y1, self.x0:x1].astype(np.uint8) * 255)
        self._scaled: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def _at(self, f: float) -> tuple[np.ndarray, np.ndarray]:
        if f not in self._scaled:
            tpl, mask = self._full
            if f < 1.0:
                tpl = cv2.resize(tpl, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
                mask = cv2.resize(mask, (tpl.shape[1], tpl.shape[0]), interpolation=cv2.INTER_NEAREST)
            self._scaled[f] = (tpl, cv2.merge([mask] * 3))
        return self._scaled[f]

    def step(self, image: np.ndarray, f: float) -> np.ndarray | None:
        """``(2,)`` pixels from the object's place in the demo frame to where its colours fit best in the rollout
        frame, searched for in ``image``, that frame scaled by ``f`` (:func:`search_image`)."""
        tpl, mask = self._at(f)
        th, tw = tpl.shape[:2]
        if th >= image.shape[0] or tw >= image.shape[1] or (mask[..., 0] > 0).sum() < 4:
            return None
        score = cv2.matchTemplate(image, tpl, cv2.TM_SQDIFF, mask=mask)
        _, _, (u, v), _ = cv2.minMaxLoc(np.nan_to_num(score, nan=np.inf, posinf=np.inf))
        return np.array([u / f - self.x0, v / f - self.y0], np.float32)


def search_image(rgb: np.ndarray) -> tuple[np.ndarray, float]:
    """The rollout frame as the template search sees it (at most :data:`SEARCH_SIZE_PX` on its longer side, made
    once for all of a frame's objects), and its scale."""
    f = min(1.0, SEARCH_SIZE_PX / max(rgb.shape[:2]))
    return (cv2.resize(rgb, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1.0 else rgb), f


def _fit_pool() -> concurrent.futures.ThreadPoolExecutor:
    """The threads that run a start's searches and fits side by side (OpenCV's search and the compiled fit release
    the GIL), made once."""
    global _POOL
    if _POOL is None:
        _POOL = concurrent.futures.ThreadPoolExecutor(max_workers=FIT_THREADS, thread_name_prefix='p2r_placement')
    return _POOL


class _Object:
    """One demo object's side of placement: its points (indices ``idx``, demo pixels ``uv``), their demo 3-D
    positions ``P``, its surface model (``X0``, ``N0``, the demo's ``colours`` there) and its template."""

    def __init__(self, idx: np.ndarray, uv: np.ndarray, P: np.ndarray, X0: np.ndarray, N0: np.ndarray,
                 colours: np.ndarray, template: _Template) -> None:
        self.idx, self.uv, self.P, self.X0, self.N0, self.colours = idx, uv, P, X0, N0, colours
        self.template = template
        self.known = np.isfinite(P).all(axis=1)


class DemoPlacement:
    """The demo's side of :func:`place_objects`, built once per demo (its objects' models and templates), and
    :meth:`place`, which finds them again in each rollout's first frame."""

    def __init__(self, demo_rgb: np.ndarray, demo_depth: np.ndarray, demo_K: np.ndarray, demo_points: np.ndarray,
                 groups: np.ndarray, *, radius_px: int, depth_range: tuple[float, float],
                 demo_hide: np.ndarray | None = None) -> None:
        lo, hi = depth_range
        self.depth_range = depth_range
        demo_K = np.asarray(demo_K, np.float64)
        P = lift_points(demo_depth, demo_K, demo_points, min_depth=lo, max_depth=hi)
        self.objects: list[_Object] = []
        for g in np.unique(groups[groups >= 0]):
            idx = np.flatnonzero(groups == g)
            region = region_near(demo_points[idx], demo_depth, radius_px, tolerance=3 * FINE_TOLERANCE_M,
                                 min_depth=lo, max_depth=hi)
            if demo_hide is not None:
                region &= ~demo_hide
            X0, N0, pixels, _ = surface_model(region, demo_depth, demo_K, depth_range=depth_range)
            if len(X0) < 10:
                continue
            colours = demo_rgb[pixels[:, 1], pixels[:, 0]].astype(np.float32)
            self.objects.append(_Object(idx, demo_points[idx], P[idx], X0, N0, colours, _Template(demo_rgb, region)))

    def search(self, rgb: np.ndarray) -> concurrent.futures.Future:
        """Start the search for every object's template in the rollout's first frame ``rgb``, on a thread of its
        own: it needs no match, so it runs while the matcher does. Its result is :meth:`place`'s ``steps``."""
        def steps() -> list[np.ndarray | None]:
            image, f = search_image(rgb) if self.objects else (rgb, 1.0)
            return [obj.template.step(image, f) for obj in self.objects]

        return _fit_pool().submit(steps)

    def place(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, matched: np.ndarray, *,
              steps: concurrent.futures.Future | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(n, 2)`` the points (the placed objects' moved, the others as ``matched``, the matcher's) and
        ``(n,) bool`` which moved, in the rollout's first frame ``rgb``, ``depth`` and ``K``; ``steps``:
        :meth:`search` of the same ``rgb``, started earlier (by default it is started here)."""
        lo, hi = self.depth_range
        out, placed = np.array(matched, np.float32), np.zeros(len(matched), bool)
        K = np.asarray(K, np.float64)
        found = (self.search(rgb) if steps is None else steps).result()
        Q = lift_points(depth, K, matched, min_depth=lo, max_depth=hi)
        h, w = depth.shape[:2]
        # Every object's fits from every start are independent: they run side by side, and give what they give one
        # after the other.
        starts = [self._starts(obj, Q, step, depth, K) for obj, step in zip(self.objects, found)]
        jobs = [[_fit_pool().submit(fit_pose, obj.X0, obj.N0, depth, K, R, t, depth_range=self.depth_range)
                 for R, t in obj_starts] for obj, obj_starts in zip(self.objects, starts)]
        for obj, obj_jobs in zip(self.objects, jobs):
            fits = [job.result()[:3] for job in obj_jobs]
            fits = [(R, t, score) for R, t, score in fits if score >= MIN_SCORE_SHARE * len(obj.X0)
                    and _colour_difference(obj.colours, obj.X0 @ R.T + t, rgb, K) <= MAX_COLOUR_DIFFERENCE]
            if not fits:
                continue
            R, t, _ = max(fits, key=lambda fit: fit[2])
            idx, known = obj.idx, obj.known
            uv = project_points(obj.P[known] @ R.T + t, K)
            inside = in_image(uv, h, w)
            which = idx[known][inside]
            out[which] = uv[inside]
            placed[which] = True
        return out, placed

    def _starts(self, obj: _Object, Q: np.ndarray, step: np.ndarray | None, depth: np.ndarray,
                K: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Where ``obj``'s fits start: the matches' median step and their robust rigid fit (``Q``, the matched
        points lifted), and where its template was found (``step``, in pixels; None where it was not)."""
        lo, hi = self.depth_range
        idx, known = obj.idx, obj.known
        starts = []
        pairs = known & np.isfinite(Q[idx]).all(axis=1)
        if pairs.sum() >= 3:
            starts.append((np.eye(3), np.median(Q[idx[pairs]] - obj.P[pairs], axis=0)))
            R, t, _ = ransac_rigid(obj.P[pairs], Q[idx[pairs]], 2 * FINE_TOLERANCE_M)
            starts.append((R, t))
        if step is not None:
            Qt = lift_points(depth, K, obj.uv + step, min_depth=lo, max_depth=hi)
            found = known & np.isfinite(Qt).all(axis=1)
            if found.sum() >= 3:
                starts.append((np.eye(3), np.median(Qt[found] - obj.P[found], axis=0)))
        return starts


def place_objects(demo_rgb: np.ndarray, demo_depth: np.ndarray, demo_K: np.ndarray, demo_points: np.ndarray,
                  groups: np.ndarray, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, matched: np.ndarray, *,
                  radius_px: int, depth_range: tuple[float, float],
                  demo_hide: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each demo object (``groups >= 0``) placed in the rollout's first frame (module docstring); a
    :class:`DemoPlacement` used once.

    Args:
        demo_rgb, demo_depth, demo_K: the demo's first frame (metres, NaN or 0 unknown) and its intrinsics.
        demo_points: ``(n, 2)`` the demo's points in that frame; ``groups`` ``(n,) int`` the object of each.
        rgb, depth, K: the rollout's first frame.
        matched: ``(n, 2)`` where the matcher put the points there.
        radius_px: the model is the demo's surface within this of the object's points.
        depth_range: valid depth (m).
        demo_hide: ``(h, w) bool`` the demo's agent pixels, kept out of model and template.

    Returns:
        ``(n, 2)`` points (the placed objects' moved, the others as matched) and ``(n,) bool`` which moved.
    """
    placement = DemoPlacement(demo_rgb, demo_depth, demo_K, demo_points, groups, radius_px=radius_px,
                              depth_range=depth_range, demo_hide=demo_hide)
    return placement.place(rgb, depth, K, matched)
