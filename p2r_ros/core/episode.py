"""EpisodeScorer: the one object the live node, the offline rescorer and the benchmark share.

``start(first_frame)`` matches the demo's points into the rollout's first frame, aligns them and
returns the first frame's reward; each ``step(frame)`` tracks the points into one more frame and
returns its reward; ``end()`` returns the episode return and a record. The return covers every frame
of the episode (a running sum); memory per episode is bounded by ``max_episode_frames``: the record keeps
the last that many rewards and stamps, and the sinkhorn variant that many cost rows (:attr:`EpisodeScorer.limit_note`
says what an episode longer than that lost).
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from p2r_ros.core import kernels
from p2r_ros.core.align import Alignment, fit_alignment, resolve_alignment
from p2r_ros.core.geometry import lift_points, project_points, valid_depth_fraction
from p2r_ros.core.objtrack import object_tracker, tracks_objects
from p2r_ros.core.placement import DemoPlacement
from p2r_ros.core.rigid import RigidFilter
from p2r_ros.core.match import MatchResult, PointMatcher, make_matcher
from p2r_ros.core.reward import RunningSum, make_reward
from p2r_ros.core.track import PointTracker, make_tracker
from p2r_ros.core.types import DemoTracks, EpisodeRecord, Frame
from p2r_ros.core.views import camera_change, demo_in_view, same_pose
from p2r_ros.errors import BackendError, EpisodeStateError, InputError

#: ``point_dims``: auto (3-D when demo and rollout both have depth and intrinsics), 2d, or 3d.
POINT_DIMS = ('auto', '2d', '3d')


@dataclass
class StartResult:
    """What ``start`` found.

    Attributes:
        reward: the first frame's reward.
        matched_points: ``(n, 2)`` pixels in the rollout's first frame.
        confidence: ``(n,)`` match confidence in [0, 1].
        alignment: the fitted transform.
        dims: 2 or 3.
        warnings: what the caller should tell the user (e.g. a rollout of another size than the demo).
        matcher: the matcher that found the points (``matcher``, or ``cross_view_matcher`` where the demo's
            camera is not the rollout's); ``'geometry'`` where the calibrated cameras placed them.
    """

    reward: float
    matched_points: np.ndarray
    confidence: np.ndarray
    alignment: Alignment
    dims: int
    warnings: tuple[str, ...] = ()
    matcher: str = ''


class EpisodeScorer:
    """Scores rollouts against one prepared demo, one frame at a time."""

    def __init__(self, demo: DemoTracks, config: Any, *, tracker: PointTracker | None = None,
                 matcher: PointMatcher | None = None) -> None:
        if demo.num_points == 0:
            msg = 'the demo has no kept points; prepare it again from a demo where the object moves'
            raise InputError(msg)
        self.demo = demo
        self.config = config
        self.matcher = matcher if matcher is not None else make_matcher(config)
        self._cross: PointMatcher | None = None  # cross_view_matcher, built on first use (or by warm_up)
        self._cross_error = ''
        self._tracker_given = tracker
        self._views: OrderedDict[tuple, DemoTracks] = OrderedDict()  # the demo seen from other cameras
        self._placement: DemoPlacement | None = None  # object_placement's demo side, built once
        self._active = False
        self._reset()

    def warm_up(self, *, cross_view: bool = True) -> None:
        """Do ahead of the first episode what its start would otherwise wait for: build ``cross_view_matcher`` (with
        ``cross_view``; :attr:`cross_view_note` says when it cannot be), and let the matchers prepare the demo's first
        frame (its features, when they keep any). With ``object_tracker: icp``, or ``object_placement`` and a demo
        that knows its objects, switch the process to the compiled kernels (:func:`p2r_ros.core.kernels.use_compiled`):
        numpy's fit costs about 60 ms a frame at 640x480, the compiled one about 10 (docs/performance.md)."""
        if self.objects_read_depth:
            kernels.use_compiled()
        if self.places_objects:
            self._demo_placement()
        cross = self.cross_view_matcher()[0] if cross_view else self.matcher
        for matcher in (self.matcher,) if cross is self.matcher else (self.matcher, cross):
            prepare = getattr(matcher, 'prepare_demo', None)
            if prepare is not None:
                prepare(self.demo.first_rgb)

    @property
    def cross_view_note(self) -> str:
        """Why ``cross_view_matcher`` cannot be used ('' when it can, or has not been tried)."""
        return self._cross_error

    def cross_view_matcher(self) -> tuple[PointMatcher, str, tuple[str, ...]]:
        """The matcher for a rollout camera that is not the demo's, its name, and the warning when it is
        unavailable (``matcher`` is used then)."""
        name = self.config.cross_view_matcher
        if name in ('same', self.config.matcher):
            return self.matcher, self.config.matcher, ()
        if self._cross is None and not self._cross_error:
            try:
                self._cross = make_matcher(dataclasses.replace(self.config, matcher=name))
            except BackendError as err:
                self._cross_error = (f'the {name} matcher (cross_view_matcher) is unavailable ({err}); a rollout '
                                     f'camera that is not the demo\'s is matched with {self.config.matcher}, which '
                                     'is unreliable across views')
        if self._cross is None:
            return self.matcher, self.config.matcher, (self._cross_error,)
        return self._cross, name, ()

    def other_camera(self, frame: Frame) -> str:
        """Why ``frame``'s camera is not the demo's ('' when it is, or when nothing tells): by the poses where
        both are known (farther apart than ``view_warp_min_deg`` or ``view_warp_min_m``), else by the colour
        frame_ids."""
        demo = self.demo
        if demo.camera_pose is not None and frame.camera_pose is not None:
            return self._pose_gap(frame)
        ours, theirs = str(demo.metadata.get('camera_frame') or ''), frame.camera_frame
        if ours and theirs and ours != theirs:
            return f'the demo was filmed in frame {ours!r}, the rollout in {theirs!r}'
        return ''

    def _pose_gap(self, frame: Frame) -> str:
        """How far ``frame``'s camera is from the demo's where that is more than ``view_warp_min_deg`` or
        ``view_warp_min_m`` ('' where it is not; both poses must be known)."""
        angle, distance = camera_change(self.demo.camera_pose, frame.camera_pose)
        deg = float(np.degrees(angle))
        if deg <= self.config.view_warp_min_deg and distance <= self.config.view_warp_min_m:
            return ''
        return f'the cameras are {deg:.1f} deg and {distance:.3f} m apart'

    # -- state -----------------------------------------------------------------
    def _reset(self) -> None:
        self._active = False
        self._size: tuple[int, int] | None = None
        self._dims = 2
        self._alignment: Alignment | None = None
        self._used: np.ndarray | None = None
        self._reward = None
        self._prev_3d: np.ndarray | None = None
        self._filter: RigidFilter | None = None
        self._last_reward = 0.0
        self._matched = np.zeros((0, 2), np.float32)
        self._confidence = np.zeros(0, np.float32)
        self._matcher_name = ''
        self.points_2d = np.zeros((0, 2), np.float32)
        self.visible = np.zeros(0, bool)
        limit = int(self.config.max_episode_frames)
        self._rewards: deque[float] = deque(maxlen=limit)
        self._stamps: deque[int] = deque(maxlen=limit)
        self._return = RunningSum()

    @property
    def frames(self) -> int:
        """Frames scored in the running episode (the first one included)."""
        return self._return.count

    @property
    def rewards_limited(self) -> bool:
        """True once ``max_episode_frames`` changes the rewards themselves (the sinkhorn variant's history), not
        only what the record keeps."""
        return self.config.reward == 'sinkhorn' and self._return.count > int(self.config.max_episode_frames)

    @property
    def limit_note(self) -> str:
        """What ``max_episode_frames`` cost the running episode ('' while it is not longer than that)."""
        limit, n = int(self.config.max_episode_frames), self._return.count
        if n <= limit:
            return ''
        if self.config.reward == 'sinkhorn':
            return (f'the sinkhorn reward of each frame after the first {limit} saw only the last {limit} frames '
                    f'(max_episode_frames = {limit}; this episode has {n})')
        return (f'the episode record keeps the last {limit} of {n} rewards (max_episode_frames = {limit}); the '
                'return covers all of them')

    @property
    def active(self) -> bool:
        return self._active

    def demo_for(self, frame: Frame) -> tuple[DemoTracks, tuple[str, ...]]:
        """The demo as ``frame``'s camera sees it, and the warnings on the way.

        With ``view_warp`` auto, both cameras' poses known and the cameras farther apart than ``view_warp_min_deg``
        or ``view_warp_min_m`` (``always``: any difference), the demo is moved into the rollout's view
        (:func:`p2r_ros.core.views.demo_in_view`; cached per pose, intrinsics and size). Where it should be but
        cannot be moved, the demo is used as it is, with a warning that says why.
        """
        demo = self.demo
        if self.config.view_warp == 'off' or demo.camera_pose is None or frame.camera_pose is None:
            return demo, ()
        if same_pose(demo.camera_pose, frame.camera_pose):
            return demo, ()
        if self.config.view_warp == 'auto' and not self._pose_gap(frame):
            return demo, ()  # a small change: the matcher copes, and follows what the scene moved
        if frame.K is None:
            return demo, ('the rollout camera is not the demo\'s (their poses differ), but without its camera_info '
                          'the demo cannot be moved into its view; matching across views is unreliable',)
        key = (np.asarray(frame.camera_pose, np.float64).round(6).tobytes(),
               np.asarray(frame.K, np.float64).round(6).tobytes(), frame.size)
        view = self._views.get(key)
        if view is None:
            try:
                view = demo_in_view(demo, frame.camera_pose, frame.K, frame.size, min_depth=self.config.min_depth_m,
                                    max_depth=self.config.max_depth_m)
            except InputError as err:
                return demo, (f'the rollout camera is not the demo\'s, and {err}; matching across views is '
                              'unreliable',)
            self._views[key] = view
            while len(self._views) > 4:
                self._views.popitem(last=False)
        return view, ()

    def dims_for(self, frame: Frame) -> int:
        """The point dimension an episode starting on ``frame`` will use."""
        mode = self.config.point_dims
        if mode == '2d':
            return 2
        both = self.demo.has_3d and frame.has_3d
        if mode == '3d' and not both:
            what = 'the demo was prepared without depth' if not self.demo.has_3d else \
                'the rollout frame lacks depth or camera_info'
            msg = f'point_dims is 3d but {what}; provide depth and camera_info, or use point_dims auto/2d'
            raise InputError(msg)
        return 3 if both else 2

    # -- episode ---------------------------------------------------------------
    def start(self, first_frame: Frame) -> StartResult:
        """Match, align, start tracking; returns the first frame's reward and what was matched."""
        if self._active:
            msg = 'an episode is already running; end it before starting another'
            raise EpisodeStateError(msg)
        frame = first_frame.validated()
        dims = self.dims_for(frame)
        if dims == 3 and valid_depth_fraction(frame.depth, min_depth=self.config.min_depth_m,
                                              max_depth=self.config.max_depth_m) == 0.0:
            msg = ('the first frame\'s depth has no valid value (all NaN, zero or out of range); '
                   'check the depth stream, or use point_dims 2d')
            raise InputError(msg)
        demo, warnings = self.demo_for(frame)
        warnings += self._size_check(demo, frame, dims)
        alignment_name = resolve_alignment(self.config.alignment, dims)
        steps = None
        if demo is not self.demo and self.config.view_match == 'geometry':
            # Calibrated cameras: the demo's points lie where the rollout camera sees them.
            result = MatchResult(demo.tracks_2d[0].copy(), np.ones(demo.num_points, np.float32))
            matcher_name = 'geometry'
        else:
            matcher, matcher_name = self.matcher, self.config.matcher
            # object_placement's template searches need no match: they run while the matcher does.
            steps = self._demo_placement().search(frame.rgb) if self._will_place(demo, frame) else None
            if demo is self.demo and self.other_camera(frame):
                # Another camera, and the demo was not moved into its view: the cross-view matcher.
                matcher, matcher_name, more = self.cross_view_matcher()
                warnings += more
            result = matcher.match(demo.first_rgb, demo.tracks_2d[0], frame.rgb,
                                   demo_mask=demo.first_agent_mask, rollout_mask=frame.agent_mask)
        matched = np.asarray(result.points, np.float32)
        h, w = frame.size
        matched[:, 0] = np.clip(matched[:, 0], 0, w - 1)
        matched[:, 1] = np.clip(matched[:, 1], 0, h - 1)
        if steps is not None:
            # object_placement: each demo object's matched points moved to where it is found in this frame.
            matched[:] = self._demo_placement().place(frame.rgb, frame.depth, frame.K, matched, steps=steps)[0]
        if dims == 3:
            x0 = lift_points(frame.depth, frame.K, matched, min_depth=self.config.min_depth_m,
                             max_depth=self.config.max_depth_m)
        else:
            x0 = matched.astype(np.float64)
        alignment = fit_alignment(alignment_name, x0, demo.tracks(dims)[0].astype(np.float64),
                                  config=self.config, confidence=result.confidence)
        used = alignment.inliers.copy()
        if used.sum() < min(3, len(used)):
            used = np.isfinite(x0).all(axis=1)
        tracker = self._tracker_given
        if tracker is None:
            tracker = make_tracker(self.config)
            if demo.groups is not None and frame.has_3d:
                # object_tracker icp: the matched points of each demo object (the alignment's inliers) move as one;
                # not those of an object that the fit held still in the demo (it loses that object from these
                # points: the gripper covers them, docs/benchmark_findings.md), which the point tracker follows.
                held = np.isin(demo.groups, demo.metadata.get('object_tracker_held_groups', []))
                tracker = object_tracker(tracker, np.where(used & ~held, demo.groups, -1), w, self.config,
                                         use_agent_mask=bool(self.config.agent_occlusion))
            elif tracks_objects(self.config, demo.groups):
                warnings += (f'object_tracker is icp but this rollout\'s first frame has no depth or intrinsics: its '
                             f'points are tracked by {tracker.name} alone; provide depth and camera_info',)
        tracker.start(frame, matched)
        self._tracker = tracker
        self._filter = None
        if demo.groups is not None and self.config.rigid_filter:
            # Points on one demo object share its motion: keep the rollout's points to it.
            groups = np.where(used & np.isfinite(x0).all(axis=1), demo.groups, -1)
            if (groups >= 0).sum() >= 3:
                threshold = self.config.rigid_filter_threshold_m if dims == 3 else self.config.rigid_filter_threshold_px
                self._filter = RigidFilter(x0, groups, threshold=threshold)
        self._reward = make_reward(self.config.reward, demo.tracks(dims)[:, used],
                                   epsilon=self.config.sinkhorn_epsilon,
                                   max_frames=self.config.max_episode_frames)
        self._active = True
        self._size = frame.size
        self._dims = dims
        self._alignment = alignment
        self._used = used
        self._prev_3d = x0 if dims == 3 else None
        self._matched = matched
        self._confidence = np.asarray(result.confidence, np.float32)
        self._matcher_name = matcher_name
        self.points_2d = matched.copy()
        self.visible = np.ones(len(matched), bool)
        reward = self._score(x0, frame.stamp_ns)
        return StartResult(reward, matched, self._confidence, alignment, dims, warnings, matcher_name)

    @property
    def objects_read_depth(self) -> bool:
        """Whether a rollout's depth serves the demo's objects, in 2-D too: the object tracker fits them to it, or
        the start finds them again in it (:attr:`places_objects`). A demo whose points know no objects needs none."""
        return tracks_objects(self.config, self.demo.groups) or self.places_objects

    @property
    def places_objects(self) -> bool:
        """Whether an episode start finds the demo's objects again in the rollout's depth (``object_placement``,
        a demo whose points know their objects, with its first frame's depth): a live rollout then needs depth."""
        demo = self.demo
        return bool(self.config.object_placement and demo.groups is not None and demo.first_depth is not None
                    and demo.K is not None)

    def _will_place(self, demo: DemoTracks, frame: Frame) -> bool:
        """Whether this start places the demo's objects (:meth:`p2r_ros.core.placement.DemoPlacement.place`): only
        with the demo's own camera, and depth on both sides."""
        return self.places_objects and demo is self.demo and frame.has_3d and not self.other_camera(frame)

    def _demo_placement(self) -> DemoPlacement:
        """The demo's side of ``object_placement`` (its objects' models and templates), built once per demo (by
        :meth:`warm_up`, or the first episode start); its radius is in the demo's seed-grid steps."""
        if self._placement is None:
            demo = self.demo
            radius = int(np.ceil(self.config.object_placement_radius * demo.first_rgb.shape[1] / self.config.grid_size))
            self._placement = DemoPlacement(demo.first_rgb, demo.first_depth, demo.K, demo.tracks_2d[0], demo.groups,
                                            radius_px=radius,
                                            depth_range=(self.config.min_depth_m, self.config.max_depth_m),
                                            demo_hide=demo.first_agent_mask)
        return self._placement

    def _size_check(self, demo: DemoTracks, frame: Frame, dims: int) -> tuple[str, ...]:
        """The warning for a rollout of another image size than the demo's: it is scored all the same."""
        demo_h, demo_w = demo.first_rgb.shape[:2]
        h, w = frame.size
        if (h, w) == (demo_h, demo_w):
            return ()
        sizes = f'the rollout is {w}x{h} px and the demo {demo_w}x{demo_h} px: matching across sizes is less reliable'
        if dims == 2:
            return (f'{sizes}, and 2-D rewards are pixel distances on two scales; give the camera the demo\'s size, '
                    'or score in 3-D (depth and camera_info)',)
        return (f'{sizes} (3-D rewards are metres, comparable across sizes)',)

    def step(self, frame: Frame) -> float:
        """Track into ``frame`` and return its reward."""
        if not self._active:
            msg = 'no episode is running; call start(first_frame) first'
            raise EpisodeStateError(msg)
        frame = frame.validated()
        if frame.size != self._size:
            msg = (f'frame size changed from {self._size[1]}x{self._size[0]} to {frame.size[1]}x{frame.size[0]} px '
                   'mid-episode; end the episode and start a new one at the new size')
            raise InputError(msg)
        if self._dims == 3 and not frame.has_3d:
            msg = 'this episode uses 3-D points but the frame lacks depth or camera_info; keep depth on, ' \
                  'or start the episode with point_dims 2d'
            raise InputError(msg)
        step = self._tracker.step(frame)
        self.points_2d, self.visible = step.points, step.visible
        if self._dims == 3:
            # A point in a depth hole keeps its last valid 3-D position.
            x = lift_points(frame.depth, frame.K, step.points, min_depth=self.config.min_depth_m,
                            max_depth=self.config.max_depth_m, hold=self._prev_3d)
            on_objects = getattr(self._tracker, 'points_3d', None)
            if on_objects is not None:
                x = np.where(np.isfinite(on_objects), on_objects, x)  # where its object's fit puts the point
        else:
            x = step.points.astype(np.float64)
        if self._filter is not None:
            kept = self._filter.step(x, step.visible)
            x = kept.points
            lost = np.flatnonzero(~kept.inliers & (self._filter.groups >= 0))
            uv = project_points(x[lost], frame.K) if self._dims == 3 else x[lost]
            ok = np.isfinite(uv).all(axis=1)
            if ok.any():
                correct = getattr(self._tracker, 'correct', None)
                if correct is not None:
                    # The tracker goes on from where the object's motion puts the points it lost.
                    correct(lost[ok], uv[ok].astype(np.float32))
                self.points_2d = self.points_2d.copy()
                self.points_2d[lost[ok]] = uv[ok]
        if self._dims == 3:
            self._prev_3d = x
        return self._score(x, frame.stamp_ns)

    def _score(self, x: np.ndarray, stamp_ns: int) -> float:
        aligned = self._alignment.apply(x)
        r = float(self._reward.step(aligned[self._used]))
        if not np.isfinite(r):
            r = self._last_reward  # no usable point this frame: hold the last reward
        self._last_reward = r
        self._rewards.append(r)
        self._stamps.append(int(stamp_ns))
        self._return.add(r)
        return r

    def end(self) -> EpisodeRecord:
        """Finish the episode: its return (sum of rewards / length) and a record; resets the scorer."""
        if not self._active:
            msg = 'no episode is running; start one before ending it'
            raise EpisodeStateError(msg)
        rewards = np.array(self._rewards, dtype=np.float64)
        record = EpisodeRecord(
            rewards=rewards,
            stamps_ns=np.array(self._stamps, dtype=np.int64),
            episode_return=self._return.mean,
            dims=self._dims,
            num_points=int(self._used.sum()),
            matched_points=self._matched,
            match_confidence=self._confidence,
            inliers=self._used,
            alignment=self._alignment.as_dict(),
            truncated=self._return.count > len(rewards),
            frames=self._return.count,
            limit_note=self.limit_note,
            rewards_limited=self.rewards_limited,
            matcher=self._matcher_name,
        )
        self._reset()
        return record

    def abort(self) -> None:
        """Drop a running episode without a record."""
        self._reset()

    def score(self, frames: Iterable[Frame]) -> EpisodeRecord:
        """Score a whole rollout: ``start`` on the first frame, ``step`` on the rest, ``end``."""
        it = iter(frames)
        try:
            first = next(it)
        except StopIteration:
            msg = 'the rollout has no frames; check the file and the colour topic name'
            raise InputError(msg) from None
        self.start(first)
        try:
            for frame in it:
                self.step(frame)
        except BaseException:
            self.abort()
            raise
        return self.end()

