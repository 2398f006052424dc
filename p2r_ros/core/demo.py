"""Demo preparation (paper Sec. 3.1): grid seed, track, keep task-relevant points, lift to 3-D.

:func:`prepare_demo` turns demo frames into :class:`DemoTracks`; :func:`save_demo` and
:func:`load_demo_npz` store it as a ``.npz`` with its parameters and the hash of its source, so
a node starts without re-tracking.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import cv2
import numpy as np

from p2r_ros import __version__
from p2r_ros.config import config_to_dict
from p2r_ros.core.geometry import (depth_tolerance, fill_nan_over_time, lift_points, sample_depth,
                                   valid_depth_fraction)
from p2r_ros.core.objtrack import object_tracker, tracks_objects
from p2r_ros.core.track import dilate_mask, make_tracker, mask_at, sample_image, to_gray, track_sequence
from p2r_ros.core.types import DemoTracks, Frame
from p2r_ros.errors import DemoError, InputError

#: Bumped whenever the layout of a prepared demo changes; older files are refused.
DEMO_FORMAT_VERSION = 3


def grid_points(height: int, width: int, n: int) -> np.ndarray:
    """``(n*n, 2) float32``: a uniform ``n x n`` grid of pixel ``(u, v)`` cell centres."""
    us = (np.arange(n) + 0.5) * width / n
    vs = (np.arange(n) + 0.5) * height / n
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float32)


def check_frames(frames: Sequence[Frame], what: str = 'demo') -> list[Frame]:
    """Validate a frame sequence: at least two frames, all of one size."""
    frames = list(frames)
    if len(frames) == 0:
        msg = f'the {what} has no frames; check the file and the colour topic name'
        raise DemoError(msg)
    if len(frames) < 2:
        msg = f'the {what} has a single frame; a demo needs at least two frames to show motion'
        raise DemoError(msg)
    size = frames[0].validated().size
    for i, f in enumerate(frames[1:], start=1):
        if f.validated().size != size:
            msg = (f'{what} frame {i} is {f.size[1]}x{f.size[0]} px but frame 0 is {size[1]}x{size[0]} px; '
                   'all frames of a video must have one size')
            raise InputError(msg)
    return frames


def unchanged_at_seeds(frames: Sequence[Frame], seeds: np.ndarray, *, patch: int = 7,
                       threshold: float = 8.0, use_masks: bool = True) -> np.ndarray:
    """``(N,) bool``: the image around each seed looks, late in the demo, as it did in the first frame.

    Change detection that does not depend on tracking: a point that truly stayed put still
    shows its patch at its seed position at the end, even when the tracker drifted off it
    (dragged by the agent passing over, or by a moving edge next to it). Each seed is judged on
    the latest frame of the second half in which the agent does not cover its patch (when masks
    are known); a seed covered in all of them cannot be judged and is left to its track.
    """
    g0 = to_gray(frames[0].rgb).astype(np.float32)
    n = len(seeds)
    result = np.zeros(n, bool)
    undecided = np.ones(n, bool)
    H = len(frames)
    for t in range(H - 1, H // 2 - 1, -1):
        if not undecided.any():
            break
        f = frames[t]
        diff = cv2.blur(np.abs(g0 - to_gray(f.rgb).astype(np.float32)), (patch, patch))
        usable = undecided.copy()
        if use_masks and f.agent_mask is not None:
            covered = cv2.blur(f.agent_mask.astype(np.float32), (patch, patch))
            usable &= sample_image(covered, seeds) == 0
        result[usable] = sample_image(diff, seeds[usable]) < threshold
        undecided &= ~usable
        if not use_masks or f.agent_mask is None:
            break
    return result


def departed_at_seeds(frames: Sequence[Frame], seeds: np.ndarray, config: Any, *, min_frames: int = 2) -> np.ndarray:
    """``(N,) bool``: the surface at each seed left its first-frame pixel, as the depth there shows it.

    A fixed camera sees a surface that stays put at its own depth, or sees something nearer in front of it
    (the arm passing over it, an object sliding over it); it never sees farther than that surface until the
    surface itself goes. So a seed whose depth, in at least ``min_frames`` later frames, is farther than the
    first frame's by more than the depth tolerance (``depth_tolerance_m`` plus ``depth_tolerance_fraction`` of
    the depth) is on something that moved. The test reads pixels, not tracks: a tracker that drags a
    background point along cannot make it pass. The depth is the 25th percentile of a 3x3 window
    (:func:`~p2r_ros.core.geometry.sample_depth`), so that a flying pixel at an edge does not count as farther.
    A surface that moves only towards the camera, or within its own outline, does not pass.
    Seeds without valid depth in the first frame do not pass. Frames without depth are skipped.
    """
    n = len(seeds)
    if n == 0 or frames[0].depth is None:
        return np.zeros(n, bool)
    rng = {'min_depth': config.min_depth_m, 'max_depth': config.max_depth_m, 'radius': 1}
    d0 = sample_depth(frames[0].depth, seeds, **rng)
    tol = depth_tolerance(config, np.nan_to_num(d0, nan=0.0))
    farther = np.zeros(n, int)
    for f in frames[1:]:
        if f.depth is None:
            continue
        d = sample_depth(f.depth, seeds, **rng)
        farther += (np.isfinite(d) & np.isfinite(d0) & (d > d0 + tol)).astype(int)
    return farther >= min_frames


def _uses_masks(masks: Sequence[np.ndarray | None], config: Any) -> bool:
    """Whether the demo's agent masks are used: ``use_agent_mask`` and a mask with every frame."""
    return bool(config.use_agent_mask) and all(m is not None for m in masks)


def _moves_early(disp: np.ndarray, config: Any) -> np.ndarray:
    """``(N,) bool`` tracks taken for the agent by motion onset: the agent moves first and objects move
    once it reaches them, so a track already moving in the first ``agent_heuristic_fraction`` of the demo
    is the agent's. ``disp (H, N)``: each track's distance from its start, px."""
    onset = max(1, int(round(config.agent_heuristic_fraction * (disp.shape[0] - 1))))
    return disp[: onset + 1].max(axis=0) > max(config.min_motion_px, 1.0)


def select_task_points(
    tracks: np.ndarray,
    visible: np.ndarray,
    masks: list[np.ndarray | None],
    config: Any,
    *,
    frames: Sequence[Frame] | None = None,
    departed: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, int]]:
    """Decide which demo tracks are task-relevant object points.

    Args:
        tracks: ``(H, N, 2)`` pixels. visible: ``(H, N)`` bool.
        masks: per-frame agent masks (``None`` where unknown).
        frames: the demo frames, for change detection at the seeds (:func:`unchanged_at_seeds`).
        departed: ``(N,) bool`` seeds whose surface was seen to leave (:func:`departed_at_seeds`), or None:
            where given, the others are stationary, whatever their tracks did. With it and agent masks, the
            agent is the masks' alone: the motion-onset heuristic would take an object that the agent
            reaches early for the agent. With it, tracks that are hidden for long or at the end are not
            dropped as lost: the departure vouches for them (an object the gripper holds is hidden at the end);
            and a track is stationary below ``min_motion_px`` alone, not below ``min_motion_fraction`` of the
            larger motions in view.

    Returns:
        ``(N,) bool`` keep flags, and counts of what was dropped and why.
    """
    H, N = visible.shape
    have_masks = _uses_masks(masks, config)
    disp = np.linalg.norm(tracks - tracks[0:1], axis=2)  # (H, N)
    max_disp = disp.max(axis=0)
    # With masks, points on the agent in the first frame go too, beside the motion onset. (Measured
    # on the benchmark: the two together beat either alone, and later mask tests, such as "on the
    # agent at the end", drop the very object points the gripper holds; see docs/benchmarks.md.)
    agent = _moves_early(disp, config) if departed is None or not have_masks else np.zeros(N, bool)
    if have_masks:
        reach = config.agent_mask_dilate_px + config.lk_window_px // 2
        agent |= mask_at(dilate_mask(masks[0], config.agent_mask_dilate_px), tracks[0])
        near_agent = np.stack([mask_at(dilate_mask(m, reach), tracks[t]) for t, m in enumerate(masks)])
    # The goal is the last frame: a point not seen near it is unreliable; so is one the tracker lost
    # for a while with no agent to explain it (occluded by the moving object, then re-found elsewhere).
    lost = np.zeros(N, bool)
    if departed is None:
        lost = (visible.mean(axis=0) < 0.5) | ~visible[-max(1, H // 5):].any(axis=0)
        unexplained = ~visible & ~near_agent if have_masks else ~visible
        lost |= _longest_run(unexplained) > max(3, H // 10)
    # Where the depth vouches for the motion, a track need only move ``min_motion_px``: a part that moves a few
    # pixels (a button's cap, 3 px tracked) is not held to a share of what the larger motions in view moved.
    threshold = config.min_motion_px
    if departed is None and (~agent).any():
        threshold = max(threshold, config.min_motion_fraction * np.percentile(max_disp[~agent], 90))
    stationary = max_disp < threshold
    if frames is not None:
        stationary |= unchanged_at_seeds(frames, tracks[0], use_masks=have_masks)
    if departed is not None:
        stationary |= ~departed
    keep = ~agent & ~stationary & ~lost
    counts = {
        'seeded': int(N),
        'dropped_agent': int(agent.sum()),
        'dropped_stationary': int((stationary & ~agent).sum()),
        'dropped_lost': int((lost & ~agent & ~stationary).sum()),
        'kept': int(keep.sum()),
        'agent_from_masks': int(have_masks),
    }
    return keep, counts


def _longest_run(flags: np.ndarray) -> np.ndarray:
    """``(N,)`` length of the longest run of True along axis 0 of ``(H, N)`` flags."""
    best = np.zeros(flags.shape[1], int)
    run = np.zeros(flags.shape[1], int)
    for row in flags:
        run = np.where(row, run + 1, 0)
        best = np.maximum(best, run)
    return best


def lift_tracks(frames: Sequence[Frame], tracks_2d: np.ndarray, config: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(H, n, 3)`` metres for ``(H, n, 2)`` pixel tracks, and ``(n,)`` which points have depth.

    Points without valid depth in a frame take it from the nearest frame in time that has it.
    """
    H, n, _ = tracks_2d.shape
    out = np.full((H, n, 3), np.nan)
    for t, f in enumerate(frames):
        if f.depth is None or f.K is None:
            continue
        out[t] = lift_points(f.depth, f.K, tracks_2d[t], min_depth=config.min_depth_m,
                             max_depth=config.max_depth_m)
    has = np.isfinite(out).all(axis=2).mean(axis=0) >= 0.5
    return fill_nan_over_time(out).astype(np.float32), has


def demo_uses_3d(frames: Sequence[Frame], config: Any) -> bool:
    """Whether to lift the demo to 3-D under ``config.point_dims``; raises on unusable depth."""
    with_depth = all(f.has_3d for f in frames)
    if config.point_dims == '2d':
        return False
    if not with_depth:
        if config.point_dims == '3d':
            msg = 'point_dims is 3d but the demo lacks depth or camera_info in some frames; ' \
                  'record depth with camera_info, or use point_dims auto/2d'
            raise DemoError(msg)
        return False
    if not demo_has_depth(frames, config):
        msg = ('the demo depth has no valid value (all NaN, zero or out of range); check the depth topic '
               'and its encoding (16UC1 mm or 32FC1 m), or prepare with point_dims 2d')
        raise DemoError(msg)
    return True


@dataclass
class SeedSelection:
    """Every seed of a demo, tracked, and the verdict on each.

    Attributes:
        seeds: ``(N, 2) float32`` pixels in the first frame.
        tracks: ``(H, N, 2) float32`` pixels; visible: ``(H, N) bool``.
        keep: ``(N,) bool``: task-relevant object points.
        counts: how many seeds were dropped and why.
        group: ``(N,) int`` the object each kept seed lies on (0, 1, ...; -1 for others), or None
            when the selection does not know objects (``point_selection: motion``).
        tracks_3d: ``(H, N, 3)`` metres where the selection knows them (NaN elsewhere), or None.
        held_groups: the groups that the object tracker held still in the demo (:func:`_held_still`), or whose
            goal it put where the demo played backward finds no object (``object_goal_check``): it cannot follow them
            from these points, and leaves them to the point tracker in the rollouts too.
        backward_found: the rigid selection's backward check, ``(H, W) bool`` each: where the demo played
            backward finds objects in the last frame, one mask per backward draw made.
    """

    seeds: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    keep: np.ndarray
    counts: dict[str, int]
    group: np.ndarray | None = None
    tracks_3d: np.ndarray | None = None
    held_groups: tuple[int, ...] = ()
    backward_found: tuple[np.ndarray, ...] = ()


def changed_region(frames: Sequence[Frame], config: Any) -> np.ndarray:
    """``(H, W) bool``: pixels whose depth or brightness differed from the first frame's in some later
    frame, apart from where the agent was (where masks are known): where the task's objects were,
    and went."""
    first = frames[0]
    g0 = cv2.GaussianBlur(to_gray(first.rgb), (3, 3), 0).astype(np.int16)
    d0 = None if first.depth is None else np.nan_to_num(first.depth, nan=0.0)
    masks = config.use_agent_mask and all(f.agent_mask is not None for f in frames)
    reach = config.agent_mask_dilate_px + 1
    agent0 = dilate_mask(first.agent_mask, reach) if masks else None
    changed = np.zeros(first.size, bool)
    for f in frames[1:]:
        c = np.abs(g0 - cv2.GaussianBlur(to_gray(f.rgb), (3, 3), 0).astype(np.int16)) > 20
        if d0 is not None and f.depth is not None:
            d1 = np.nan_to_num(f.depth, nan=0.0)
            c |= (d0 > 0) & (d1 > 0) & (np.abs(d0 - d1) > depth_tolerance(config, d0))
        if masks:
            c &= ~agent0 & ~dilate_mask(f.agent_mask, reach)
        changed |= c
    # OpenCV's MORPH_OPEN with this even kernel moves the region a pixel down and right. Opened where it is
    # (open_2x2), the rigid selection measured worse (precision on tier A, the ranking on tier D; "Directions
    # measured" in docs/benchmark_findings.md), so the shifted opening stays.
    opened = cv2.morphologyEx(changed.astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    return opened > 0


def departed_region(frames: Sequence[Frame], config: Any, *, min_frames: int = 2) -> np.ndarray:
    """``(H, W) bool``: first-frame pixels whose surface the depth shows leaving (:func:`departed_at_seeds`'s test,
    at every pixel): farther than in the first frame by more than the depth tolerance in at least ``min_frames``
    later frames. Nothing in front of a surface can make it look farther, so this holds only where the surface
    itself went: the task's objects where they were, and the agent where it was in the first frame (left out where
    masks are known). It finds an object that moves a few pixels under the gripper, where brightness changes
    (:func:`changed_region`) lie within the agent's reach. Empty without depth."""
    first = frames[0]
    if first.depth is None:
        return np.zeros(first.size, bool)
    d0 = np.nan_to_num(first.depth.astype(np.float32), nan=0.0)
    valid0 = (d0 >= config.min_depth_m) & (d0 <= config.max_depth_m)
    tol = depth_tolerance(config, d0)
    farther = np.zeros(first.size, np.int32)
    for f in frames[1:]:
        if f.depth is None:
            continue
        d = np.nan_to_num(f.depth.astype(np.float32), nan=0.0)
        farther += (valid0 & (d > d0 + tol) & (d <= config.max_depth_m)).astype(np.int32)
    region = farther >= min_frames
    if _uses_masks([f.agent_mask for f in frames], config):
        region &= ~dilate_mask(first.agent_mask, config.agent_mask_dilate_px + 1)
    return open_2x2(region)


def open_2x2(region: np.ndarray) -> np.ndarray:
    """``region`` (bool) opened by a 2x2 square, where it is: what survives is every 2x2 block that lies wholly
    inside. OpenCV anchors both steps of an even kernel at the same corner, so its MORPH_OPEN would move the
    region a pixel down and right; here the erosion and the dilation take opposite corners."""
    square = np.ones((2, 2), np.uint8)
    opened = cv2.dilate(cv2.erode(region.astype(np.uint8), square, anchor=(0, 0)), square, anchor=(1, 1))
    return opened > 0


#: At most this many extra seeds are put into the region that changed.
MAX_DENSE_SEEDS = 800


def dense_seeds(region: np.ndarray, grid_step: float) -> np.ndarray:
    """``(m, 2) float32``: seeds on a lattice finer than the grid's (half its step, or as fine as
    :data:`MAX_DENSE_SEEDS` allows, down to a pixel) inside ``region``, offset from the grid's points."""
    area = int(region.sum())
    if area == 0:
        return np.zeros((0, 2), np.float32)
    step = max(1.0, min(grid_step / 2.0, np.sqrt(area / MAX_DENSE_SEEDS)))
    h, w = region.shape
    us = np.arange(step / 2.0 + grid_step / 4.0, w, step)
    vs = np.arange(step / 2.0 + grid_step / 4.0, h, step)
    uu, vv = np.meshgrid(us, vs)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1)
    inside = region[np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1), np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)]
    return pts[inside].astype(np.float32)


def _spread(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` of ``(n, 2)`` points spread over them (farthest-point sampling from the centre)."""
    n = len(points)
    if n <= k:
        return np.arange(n)
    chosen = [int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.sort(np.array(chosen))


def _demo_tracker(config: Any, *, max_agent_share: float = 0.25) -> Any:
    """The demo's tracker: the configured one, hiding points that the agent covers where masks are used
    (with LK: also points whose window is more than ``max_agent_share`` agent)."""
    if config.tracker == 'lk':
        from p2r_ros.core.track import _make_lk, gate_by_depth

        return gate_by_depth(_make_lk(config, use_agent_mask=config.use_agent_mask, max_agent_share=max_agent_share),
                             config)
    return make_tracker(replace(config, agent_occlusion=bool(config.use_agent_mask)))


def demo_has_depth(frames: Sequence[Frame], config: Any) -> bool:
    """Whether every demo frame has depth and intrinsics, and some of the depth is valid."""
    return all(f.has_3d for f in frames) and any(
        valid_depth_fraction(f.depth, min_depth=config.min_depth_m, max_depth=config.max_depth_m) > 0 for f in frames)


def select_seeds(frames: Sequence[Frame], config: Any) -> SeedSelection:
    """Seed the first demo frame, track every seed through the demo and decide which to keep.

    With ``point_selection: rigid`` and an RGB-D demo (whatever ``point_dims`` scores in), the objects are found as rigid
    motions (:func:`_rigid_selection`); where none is found, or none passes its check against the demo
    played backward, and with ``point_selection: motion``, tracks that move and are not the agent's are
    kept (:func:`select_task_points`).
    """
    frames = list(frames)
    counts: dict[str, int] = {}
    depth = demo_has_depth(frames, config)
    if config.point_selection == 'rigid' and depth:
        sel = _rigid_selection(frames, config)
        if sel.keep.any():
            return _objects_tracked(frames, sel, config)
        counts = {k: v for k, v in sel.counts.items() if k.startswith('rigid_')}
        # Where it keeps nothing, its tracks are the seeds' own (the departure selection's too).
        tracked = (sel.seeds, sel.tracks, sel.visible)
    else:
        tracked = None
    if depth and config.departure_check:
        sel = _departed_selection(frames, config, tracked)
        if sel.keep.sum() >= MIN_DEPARTED_POINTS:
            sel.counts.update(counts)
            return _objects_tracked(frames, sel, config)
        counts['departed_kept'] = int(sel.keep.sum())
    h, w = frames[0].size
    seeds = grid_points(h, w, config.grid_size)
    tracks, visible = track_sequence(make_tracker(config), frames, seeds)
    keep, motion_counts = select_task_points(tracks, visible, [f.agent_mask for f in frames], config, frames=frames)
    if counts:
        motion_counts['fallback_motion'] = 1
        motion_counts.update(counts)
    return SeedSelection(seeds, tracks, visible, keep, motion_counts)


def _objects_tracked(frames: Sequence[Frame], sel: SeedSelection, config: Any) -> SeedSelection:
    """``sel`` with its kept points' tracks, visibility and 3-D tracks from their objects' rigid motions in the
    depth (:class:`p2r_ros.core.objtrack.ObjectTracker`) where ``object_tracker`` is ``icp``; else ``sel``."""
    if not tracks_objects(config, sel.group):
        return sel
    idx = np.flatnonzero(sel.keep & (sel.group >= 0))
    if not len(idx):
        return sel
    tracker = object_tracker(_demo_tracker(config), sel.group[idx], frames[0].size[1], config,
                             use_agent_mask=bool(config.use_agent_mask))
    tracks, visible, tracks_3d = track_sequence(tracker, frames, sel.seeds[idx], with_3d=True)
    # The rigid selection's objects: against their motion, in metres. The departure selection's: the depth saw each
    # of their surfaces leave, so a fit that moves one less than min_motion_px lost it.
    if sel.tracks_3d is not None:
        held = _held_still(sel.tracks_3d[:, idx], tracks_3d, sel.group[idx])
    else:
        held = _held_still(None, tracks, sel.group[idx], least=config.min_motion_px)
    lost = np.zeros_like(held)
    if config.object_goal_check:
        lost = _off_backward_objects(sel.backward_found, tracks[-1], sel.group[idx]) & ~held
    if lost.any():
        sel.counts['object_tracker_lost_goal'] = int(lost.sum())
        held |= lost
    if held.any():  # the fit held still (or lost) an object that the selection saw move: its motion's tracks stay
        tracks[:, held], visible[:, held] = sel.tracks[:, idx[held]], sel.visible[:, idx[held]]
        if sel.tracks_3d is not None:
            tracks_3d[:, held] = sel.tracks_3d[:, idx[held]]
        sel.counts['object_tracker_held_still'] = int(held.sum())
        sel.held_groups = tuple(int(g) for g in np.unique(sel.group[idx[held]]))
    sel.tracks = sel.tracks.copy()
    sel.visible = sel.visible.copy()
    sel.tracks[:, idx], sel.visible[:, idx] = tracks, visible
    if sel.tracks_3d is not None:
        sel.tracks_3d = sel.tracks_3d.copy()
        sel.tracks_3d[:, idx] = np.where(np.isfinite(tracks_3d), tracks_3d, sel.tracks_3d[:, idx])
    sel.counts['object_tracked'] = int(len(idx))
    return sel


#: The object tracker held an object still where it moved less than this share of what the rigid selection's
#: motion moved it (:func:`_held_still`).
MIN_TRACKED_MOTION_SHARE = 0.25


def _held_still(selected: np.ndarray | None, tracked: np.ndarray, group: np.ndarray, *, least: float = 0.0
                ) -> np.ndarray:
    """``(n,) bool``: the points of each object whose tracks by the object tracker (``tracked``, ``(H, n, d)``)
    move less than :data:`MIN_TRACKED_MOTION_SHARE` of what the rigid selection's motion moved them (``selected``,
    ``(H, n, d)``, in the same units), or, with ``selected`` None (the departure selection's groups, whose motion
    only the depth saw), less than ``least`` (pixels). The selection keeps only objects it saw move, so a fit that
    holds one still has lost it (on the bundled drawer, two objects of one drawer: the fit of one stayed 13.5 px
    behind, while the motion that found it ended within 1 px; tier A's faucet handle, with the departure check:
    the fit moved it 0.1 px, the truth 19 px)."""
    held = np.zeros(len(group), bool)

    def reach(X: np.ndarray) -> float:
        with np.errstate(invalid='ignore'):
            d = np.nanmedian(np.linalg.norm(X - X[:1], axis=2), axis=1)
        return float(np.nanmax(d)) if np.isfinite(d).any() else float('nan')

    for g in np.unique(group):
        m = group == g
        fitted = reach(tracked[:, m])
        bound = least if selected is None else MIN_TRACKED_MOTION_SHARE * reach(selected[:, m])
        if np.isfinite(bound) and np.isfinite(fitted) and fitted < bound:
            held |= m
    return held


def _off_backward_objects(found: Sequence[np.ndarray], goal: np.ndarray, group: np.ndarray) -> np.ndarray:
    """``(n,) bool``: the points of each object that fails the backward check: its goal (``goal``, ``(n, 2)`` pixels in
    the demo's last frame) lies on none of the objects that the demo played backward finds (``found``, one mask per
    backward draw; :data:`MIN_BACKWARD_AGREEMENT` of its points on one). The rigid selection's motions are checked so,
    and with ``object_goal_check`` the object tracker's goals too (tier A's door, second demo: the fit lost the door
    in its swing and put its goal 40 px from the truth, the selection's motion 11 px). No masks: none fails."""
    off = np.zeros(len(group), bool)
    if not len(found):
        return off
    for g in np.unique(group):
        m = group == g
        if not any(mask_at(f, goal[m]).mean() >= MIN_BACKWARD_AGREEMENT for f in found):
            off |= m
    return off


#: The departure selection is used when it keeps at least this many points.
MIN_DEPARTED_POINTS = 3


def _departed_selection(frames: Sequence[Frame], config: Any,
                        tracked: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> SeedSelection:
    """The moving points that are not the agent's, among the seeds whose surface the depth shows leaving
    (:func:`departed_at_seeds`): the seeds of :func:`_tracked_seeds` (or ``tracked``, its result where the
    rigid selection made it already). Tracks that the gripper hides at the end stay (the departure vouches
    for them). At most ``max_demo_points`` are kept, spread over the kept region."""
    h, w = frames[0].size
    seeds, tracks, visible = tracked if tracked is not None else _tracked_seeds(frames, config)
    # Dense seeds where the depth shows a surface leaving and the scene's changes put none: a part that moves a few
    # pixels under the gripper (a button's cap, a faucet's handle), whose changes all lie within the agent's reach.
    # All are tracked again together: a hidden point follows its visible neighbours (tier A's button: alone, its
    # cap's new seeds moved 0.3-1.3 px; among the others 2-5 px, as the cap did).
    more = dense_seeds(departed_region(frames, config) & ~changed_region(frames, config), w / config.grid_size)
    if len(more):
        seeds = np.vstack([seeds, more]).astype(np.float32)
        tracks, visible = track_sequence(_demo_tracker(config), frames, seeds)
    departed = departed_at_seeds(frames, seeds, config)
    keep, counts = select_task_points(tracks, visible, [f.agent_mask for f in frames], config, frames=frames,
                                      departed=departed)
    idx = np.flatnonzero(keep)
    if len(idx) > config.max_demo_points:
        keep[np.setdiff1d(idx, idx[_spread(seeds[idx], config.max_demo_points)])] = False
    group = np.full(len(seeds), -1)
    group[keep] = _clusters(seeds[keep], 2.0 * w / config.grid_size)
    counts.update({'dense_seeds': int(len(seeds) - config.grid_size ** 2), 'departed_seeds': int(len(more)),
                   'departed': int(departed.sum()),
                   'kept': int(keep.sum()),
                   'departure_selection': 1, 'departure_groups': int(group.max() + 1)})
    return SeedSelection(seeds, tracks, visible, keep, counts, group=group)


def _clusters(points: np.ndarray, link: float) -> np.ndarray:
    """``(n,) int``: the groups of ``points`` that chains of steps of at most ``link`` px join (0, 1, ...)."""
    from scipy.sparse.csgraph import connected_components

    if len(points) == 0:
        return np.full(0, -1)
    return connected_components(np.linalg.norm(points[:, None] - points[None], axis=2) <= link, directed=False)[1]


def _tracked_seeds(frames: Sequence[Frame], config: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid's seeds, then dense seeds where the scene changed (:func:`changed_region`), and their tracks and
    visibility by the demo's tracker (the agent hidden where masks are used)."""
    h, w = frames[0].size
    extra = dense_seeds(changed_region(frames, config), w / config.grid_size)
    seeds = np.vstack([grid_points(h, w, config.grid_size), extra]).astype(np.float32)
    tracks, visible = track_sequence(_demo_tracker(config), frames, seeds)
    return seeds, tracks, visible


class ObjectTracks(NamedTuple):
    """What the rigid search works on (:func:`_object_tracks`)."""

    seeds: np.ndarray  #: ``(N, 2)`` the grid and dense seeds where the scene changed
    tracks: np.ndarray  #: ``(H, N, 2)`` their occlusion-aware tracks ...
    visible: np.ndarray  #: ``(H, N) bool`` ... and visibility
    proposals: list  #: the track sets ``[(tracks, visible), ...]`` that propose motions
    agent: np.ndarray  #: ``(N,) bool`` the seeds on the agent
    counts: dict[str, int]


def _object_tracks(frames: Sequence[Frame], config: Any) -> ObjectTracks:
    """What the rigid search works on: seeds (the grid and dense seeds where the scene changed), their
    occlusion-aware tracks and visibility, the track sets that propose motions, the seeds on the agent, and counts."""
    seeds, tracks, visible = _tracked_seeds(frames, config)
    masks = [f.agent_mask for f in frames]
    have_masks = _uses_masks(masks, config)
    # A second set of tracks, hidden only where the agent covers the point itself: next to the gripper
    # that pushes it, a small object is tracked (and dragged: these tracks only propose motions).
    proposals = [(tracks, visible)]
    if have_masks and config.tracker == 'lk':
        proposals.append(track_sequence(_demo_tracker(config, max_agent_share=2.0), frames, seeds))
    if have_masks:
        agent = mask_at(dilate_mask(masks[0], config.agent_mask_dilate_px), seeds)
    else:
        agent = _moves_early(np.linalg.norm(tracks - tracks[0:1], axis=2), config)
    counts = {'seeded': int(len(seeds)), 'dense_seeds': int(len(seeds) - config.grid_size ** 2),
              'dropped_agent': int(agent.sum()), 'agent_from_masks': int(have_masks)}
    return ObjectTracks(seeds, tracks, visible, proposals, agent, counts)


def _find_objects(frames: Sequence[Frame], tracked: ObjectTracks, config: Any, draw: int
                  ) -> tuple[Any, dict[str, int]]:
    """The rigid objects among the tracks of :func:`_object_tracks` (``tracked``), found with RANSAC draw ``draw``
    (:func:`p2r_ros.core.objects.find_objects`), and counts."""
    from p2r_ros.core.objects import find_objects

    seeds, tracks, visible, proposals, agent, counts = tracked
    objects = find_objects(frames, seeds, tracks, visible, agent, config, proposals=proposals, draw=draw)
    return objects, {**counts, **{f'rigid_{k}': v for k, v in objects.counts.items()}}


#: A rigid object passes the backward check when this share of its points, where its motion puts
#: them at the end, lies on an object that the demo played backward finds in its last frame.
MIN_BACKWARD_AGREEMENT = 0.5


def _backward_objects_mask(backward: Sequence[Frame], tracked: ObjectTracks, config: Any, draw: int) -> np.ndarray:
    """``(H, W) bool``: where draw ``draw`` of the rigid search on the demo played backward (``backward``, with the
    tracks of :func:`_object_tracks` on it) finds objects in its first frame, the demo's last: its members' seeds,
    dilated by a seed-grid step."""
    h, w = backward[0].size
    back, _ = _find_objects(backward, tracked, config, draw)
    found = np.zeros((h, w), np.uint8)
    pts = np.rint(tracked.seeds[back.group >= 0]).astype(int)
    found[np.clip(pts[:, 1], 0, h - 1), np.clip(pts[:, 0], 0, w - 1)] = 1
    reach = max(1, int(np.ceil(w / config.grid_size)))
    return cv2.dilate(found, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)) > 0


def _rigid_selection(frames: Sequence[Frame], config: Any) -> SeedSelection:
    """The points on the demo's rigid objects, each object checked against the demo played backward.

    An object's motion can lose it while the agent covers it, and then its goal (where its points are
    at the end) is wrong although its points are right. Played backward, the demo starts from that
    goal: the objects found that way lie, in the demo's last frame, where the forward motion must
    have put its points. An object whose goal is not there (:data:`MIN_BACKWARD_AGREEMENT`) is dropped.

    Whether one RANSAC draw finds an object that the arm covered for a while is luck (tier A's door: one draw in
    six, in two demos of three), so the search can be drawn again, on the same tracks, while it keeps nothing, up
    to ``rigid_draws`` times (1 by default: the door's right points rank worse, docs/benchmark_findings.md). An
    object passes the backward check when the demo played backward finds it in any of as many draws (made only as
    they are needed).
    """
    forward = _object_tracks(frames, config)
    seeds, tracks, visible = forward.seeds, forward.tracks, forward.visible
    backward = frames[::-1]
    back_tracks: list[ObjectTracks] = []  # made once, when a draw first keeps an object
    found: list[np.ndarray] = []  # where each backward draw finds objects in the demo's last frame

    def found_by(draw: int) -> np.ndarray:
        if not back_tracks:
            back_tracks.append(_object_tracks(backward, config))
        while len(found) <= draw:
            found.append(_backward_objects_mask(backward, back_tracks[0], config, len(found)))
        return found[draw]

    for draw in range(config.rigid_draws):
        objects, counts = _find_objects(frames, forward, config, draw)
        keep = objects.group >= 0
        if keep.any():
            # An object passes on the first backward draw that finds it; the next draw is made for those left.
            failing = keep.copy()
            for back_draw in range(config.rigid_draws):
                if not failing.any():
                    break
                idx = np.flatnonzero(failing)
                failing[idx] = _off_backward_objects((found_by(back_draw),), objects.tracks_2d[-1, idx],
                                                     objects.group[idx])
            keep &= ~failing
            counts['rigid_backward_rejected'] = len(np.unique(objects.group[failing]))
        if keep.any():
            break
    for g in np.unique(objects.group[keep]):
        members = np.flatnonzero(keep & (objects.group == g))
        keep[np.setdiff1d(members, members[_spread(seeds[members], config.max_demo_points)])] = False
    group = np.where(keep, objects.group, -1)
    out_tracks = np.where(keep[None, :, None], objects.tracks_2d, tracks).astype(np.float32)
    out_visible = np.where(keep[None, :], objects.visible, visible)
    counts['kept'] = int(keep.sum())
    counts['rigid_draws'] = draw + 1
    return SeedSelection(seeds, out_tracks, out_visible, keep, counts, group=group, tracks_3d=objects.tracks_3d,
                         backward_found=tuple(found))


def prepare_demo(frames: Sequence[Frame], config: Any, *, source: dict[str, Any] | None = None) -> DemoTracks:
    """Track an N x N grid through the demo and keep the task-relevant object points.

    Args:
        frames: the demo, in time order, all of one size.
        config: a :class:`~p2r_ros.config.ScorerConfig`.
        source: where the frames came from (path, sha256), stored in the metadata.
    """
    frames = check_frames(frames)
    use_3d = demo_uses_3d(frames, config)
    return demo_from_selection(frames, select_seeds(frames, config), config, use_3d=use_3d,
                               source=source)


def demo_from_selection(frames: Sequence[Frame], sel: SeedSelection, config: Any, *, use_3d: bool,
                        source: dict[str, Any] | None = None) -> DemoTracks:
    """The prepared demo of a :func:`select_seeds` result (its kept points, lifted to 3-D with ``use_3d``)."""
    h, w = frames[0].size
    tracks, visible, keep, counts = sel.tracks, sel.visible, sel.keep.copy(), dict(sel.counts)
    tracks_3d = None
    # A 2-D demo filmed by a calibrated RGB-D camera keeps its points' 3-D tracks all the same: they let it
    # be seen from another calibrated camera (p2r_ros.core.views). Its 2-D points are not changed for it.
    for_view = not use_3d and frames[0].camera_pose is not None and demo_has_depth(frames, config)
    if (use_3d or for_view) and keep.any() and sel.tracks_3d is not None:
        tracks_3d = sel.tracks_3d[:, keep].astype(np.float32)
    elif use_3d and keep.any():
        t3, has_depth = lift_tracks(frames, tracks[:, keep], config)
        lifted = np.flatnonzero(keep)
        counts['dropped_no_depth'] = int((~has_depth).sum())
        keep[lifted[~has_depth]] = False
        tracks_3d = t3[:, has_depth]
    elif for_view and keep.any():
        tracks_3d = lift_tracks(frames, tracks[:, keep], config)[0]
    if for_view and tracks_3d is not None and not np.isfinite(tracks_3d[-1]).all(axis=1).any():
        tracks_3d = None  # no goal in 3-D: the demo stays 2-D only
    counts['kept'] = int(keep.sum())
    if not keep.any():
        msg = (f'every demo point was filtered out ({json.dumps(counts)}); the demo shows no object motion '
               'apart from the agent. Use a demo where the object moves, lower min_motion_px, or check '
               'the agent masks')
        raise DemoError(msg)
    metadata = {
        'format_version': DEMO_FORMAT_VERSION,
        'p2r_ros_version': __version__,
        'params': config_to_dict(config),
        'source': source or {},
        'counts': counts,
        'image_size': [int(w), int(h)],
        'frames': len(frames),
        'stamps_ns': [int(f.stamp_ns) for f in frames],
        'dims': 3 if use_3d and tracks_3d is not None else 2,
        'seed_index': np.flatnonzero(keep).tolist(),
        # The objects that the object tracker held still here: the rollouts leave them to the point tracker.
        'object_tracker_held_groups': [int(g) for g in sel.held_groups],
        'camera_frame': str(frames[0].camera_frame or ''),  # which camera filmed it (the colour frame_id)
    }
    return DemoTracks(
        tracks_2d=tracks[:, keep].astype(np.float32),
        visible=visible[:, keep],
        first_rgb=frames[0].rgb.copy(),
        tracks_3d=tracks_3d,
        groups=None if sel.group is None else sel.group[keep].astype(np.int32),
        first_agent_mask=None if frames[0].agent_mask is None else frames[0].agent_mask.copy(),
        K=None if frames[0].K is None else np.asarray(frames[0].K, dtype=np.float64),
        first_depth=None if tracks_3d is None or frames[0].depth is None else frames[0].depth.astype(np.float32),
        camera_pose=None if frames[0].camera_pose is None else np.asarray(frames[0].camera_pose, np.float64),
        metadata=metadata,
    )


def save_demo(demo: DemoTracks, path: str | Path) -> Path:
    """Write a prepared demo to ``path`` (``.npz``)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        'tracks_2d': demo.tracks_2d, 'visible': demo.visible, 'first_rgb': demo.first_rgb,
        'metadata': np.frombuffer(json.dumps(demo.metadata).encode(), dtype=np.uint8),
    }
    if demo.tracks_3d is not None:
        arrays['tracks_3d'] = demo.tracks_3d
    if demo.groups is not None:
        arrays['groups'] = demo.groups
    if demo.first_agent_mask is not None:
        arrays['first_agent_mask'] = demo.first_agent_mask
    for key in ('K', 'first_depth', 'camera_pose'):
        if getattr(demo, key) is not None:
            arrays[key] = getattr(demo, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open('wb') as fh:
        np.savez_compressed(fh, **arrays)
    return path


def load_demo_npz(path: str | Path) -> DemoTracks:
    """Read a demo written by :func:`save_demo`; raise :class:`DemoError` on any problem.

    Every array is checked for shape, dtype and consistency with the others (:func:`check_demo_arrays`),
    so that a demo that loads is one the scorer can use. Nothing is unpickled: a file that is not a
    ``.npz`` archive of plain arrays is refused.
    """
    path = Path(path)
    if not path.is_file():
        msg = f'prepared demo {path} does not exist; run `p2r-demo prepare <demo> -o {path}` first'
        raise DemoError(msg)
    again = 'prepare it again with `p2r-demo prepare`'
    if not zipfile.is_zipfile(path):
        with path.open('rb') as fh:
            head = fh.read(8)
        msg = (f'prepared demo {path} is not a .npz archive ({path.stat().st_size} bytes, starting '
               f'{head.hex() or "empty"}, are not a zip file); {again}')
        raise DemoError(msg)
    key = ''
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {}
            for key in data.files:
                arrays[key] = data[key]
    except ValueError as err:  # an array of Python objects (reading it would run code), or a bad header
        msg = (f'prepared demo {path} holds {key!r}, which is not a plain numeric array '
               f'(a prepared demo holds only such arrays); {again}')
        raise DemoError(msg) from err
    except (OSError, zipfile.BadZipFile, EOFError, zlib.error, KeyError) as err:
        msg = f'prepared demo {path} is unreadable ({err.__class__.__name__}: {err}); {again}'
        raise DemoError(msg) from err
    try:
        metadata = json.loads(bytes(arrays['metadata']).decode())
        if not isinstance(metadata, dict):
            raise ValueError('not a mapping')
    except (KeyError, ValueError, TypeError) as err:
        msg = f'{path} is not a prepared p2r_ros demo (no metadata); prepare it with `p2r-demo prepare`'
        raise DemoError(msg) from err
    version = metadata.get('format_version')
    if version != DEMO_FORMAT_VERSION:
        msg = (f'prepared demo {path} has format version {version}, this p2r_ros ({__version__}) reads '
               f'version {DEMO_FORMAT_VERSION}; {again}')
        raise DemoError(msg)
    problem = check_demo_arrays(arrays)
    if problem:
        msg = f'prepared demo {path}: {problem}; {again}'
        raise DemoError(msg)
    return DemoTracks(
        tracks_2d=arrays['tracks_2d'], visible=arrays['visible'], first_rgb=arrays['first_rgb'],
        tracks_3d=arrays.get('tracks_3d'), groups=arrays.get('groups'), first_agent_mask=arrays.get('first_agent_mask'),
        K=arrays.get('K'), first_depth=arrays.get('first_depth'), camera_pose=arrays.get('camera_pose'),
        metadata=metadata,
    )


def _kind(arr: np.ndarray, kinds: str, what: str) -> str:
    return '' if arr.dtype.kind in kinds else f'is {arr.dtype}, expected {what}'


def check_demo_arrays(arrays: dict[str, np.ndarray]) -> str:
    """What is wrong with the arrays of a prepared demo ('' when nothing is).

    Expected (H demo frames, n points, an h x w first frame): ``tracks_2d`` ``(H, n, 2)`` float px, finite in
    the first frame (matching starts there); ``visible`` ``(H, n)`` bool; ``first_rgb`` ``(h, w, 3)`` uint8;
    optional ``tracks_3d`` ``(H, n, 3)`` float m, ``groups`` ``(n,)`` int >= -1, ``first_agent_mask``
    ``(h, w)`` bool, ``K`` ``(3, 3)`` finite with positive focal lengths, ``first_depth`` ``(h, w)`` float m,
    ``camera_pose`` ``(4, 4)`` float, a rigid transform. The goal (the last frame) needs a
    finite point in every track set, and no array holds an infinity.
    """
    for key in ('tracks_2d', 'visible', 'first_rgb'):
        if key not in arrays:
            return f'{key!r} is missing'
    t2 = arrays['tracks_2d']
    if t2.ndim != 3 or t2.shape[2] != 2:
        return f"'tracks_2d' has shape {t2.shape}, expected (H frames, n points, 2)"
    H, n = t2.shape[:2]
    if H < 2 or n == 0:
        return f"'tracks_2d' holds {H} frame(s) of {n} point(s); a demo needs 2 frames or more and a point"
    rgb = arrays['first_rgb']
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        return f"'first_rgb' has shape {rgb.shape}, expected (h, w, 3) of 8x8 px or more"
    h, w = rgb.shape[:2]
    expected = {'tracks_2d': ((H, n, 2), 'f', 'float'), 'visible': ((H, n), 'b', 'bool'),
                'first_rgb': ((h, w, 3), 'u', 'uint8'), 'tracks_3d': ((H, n, 3), 'f', 'float'),
                'groups': ((n,), 'iu', 'an integer type'), 'first_agent_mask': ((h, w), 'b', 'bool'),
                'K': ((3, 3), 'f', 'float'), 'first_depth': ((h, w), 'f', 'float'),
                'camera_pose': ((4, 4), 'f', 'float')}
    for key, (shape, kinds, what) in expected.items():
        arr = arrays.get(key)
        if arr is None:
            continue
        if arr.shape != shape:
            return (f'{key!r} has shape {arr.shape}, expected {shape} to agree with tracks_2d {t2.shape} '
                    f'and first_rgb {rgb.shape}')
        wrong = _kind(arr, kinds, what) or (f'is {arr.dtype}, expected uint8' if key == 'first_rgb' and
                                            arr.dtype != np.uint8 else '')
        if wrong:
            return f'{key!r} {wrong}'
        if arr.dtype.kind == 'f' and np.isinf(arr).any():
            return f'{key!r} holds infinite values'
    if not np.isfinite(t2[0]).all():
        return "'tracks_2d' has non-finite points in the first frame, where matching starts"
    for key in ('tracks_2d', 'tracks_3d'):
        if key in arrays and not np.isfinite(arrays[key][-1]).all(axis=1).any():
            return f'{key!r} has no finite point in the last frame (the goal)'
    if 'groups' in arrays and (arrays['groups'] < -1).any():
        return "'groups' holds labels below -1 (-1: no object, 0, 1, ...: the object)"
    K = arrays.get('K')
    if K is not None and (not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0):
        return f"'K' is not a usable pinhole matrix ({K.ravel().tolist()}): fx and fy must be positive"
    if 'camera_pose' in arrays:
        from p2r_ros.core.views import check_pose

        try:
            check_pose(arrays['camera_pose'], "'camera_pose'")
        except InputError as err:
            return str(err)
    return ''
