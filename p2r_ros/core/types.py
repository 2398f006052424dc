"""Data types of the core, with their shapes and units.

Conventions: images are ``(H, W, ...)`` with row ``v`` and column ``u``; 2-D points are
``(u, v)`` in pixels; 3-D points are in the camera's optical frame (x right, y down, z forward)
in metres; stamps are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from p2r_ros.errors import InputError


@dataclass
class Frame:
    """One camera frame.

    Attributes:
        rgb: ``(H, W, 3) uint8``, RGB order.
        depth: ``(H, W) float32`` metres, NaN or 0 where unknown; ``None`` when there is no depth.
        K: ``(3, 3) float64`` pinhole intrinsics of ``rgb`` (pixels); ``None`` when unknown.
        agent_mask: ``(H, W) bool``, True on robot/agent pixels; ``None`` when unknown.
        stamp_ns: capture time, integer nanoseconds.
        camera_pose: ``(4, 4) float64`` the camera's optical frame in the world (``world = R @ optical + t``),
            from ``/tf_static``, a ``TransformStamped`` topic or parameters; ``None`` when unknown.
        camera_frame: the colour image's ``header.frame_id`` (which camera filmed it); ``''`` when unknown.
    """

    rgb: np.ndarray
    depth: np.ndarray | None = None
    K: np.ndarray | None = None
    agent_mask: np.ndarray | None = None
    stamp_ns: int = 0
    camera_pose: np.ndarray | None = None
    camera_frame: str = ''

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)`` in pixels."""
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])

    @property
    def has_3d(self) -> bool:
        return self.depth is not None and self.K is not None

    def validated(self) -> Frame:
        """Return self after checking shapes and dtypes; raise :class:`InputError` otherwise."""
        rgb = self.rgb
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
            shape = getattr(rgb, 'shape', None)
            msg = f'frame rgb must be an (H, W, 3) array, got shape {shape}; convert mono/RGBA images to RGB'
            raise InputError(msg)
        if rgb.shape[0] < 8 or rgb.shape[1] < 8:
            msg = f'frame rgb of {rgb.shape[1]}x{rgb.shape[0]} px is too small; use images of 8x8 px or more'
            raise InputError(msg)
        if rgb.dtype != np.uint8:
            msg = f'frame rgb must be uint8, got {rgb.dtype}; scale floating images to 0..255 first'
            raise InputError(msg)
        h, w = rgb.shape[:2]
        if self.depth is not None:
            d = self.depth
            if d.shape != (h, w):
                msg = f'depth is {d.shape[1]}x{d.shape[0]} px but colour is {w}x{h} px; register depth to colour'
                raise InputError(msg)
            if d.dtype != np.float32:
                self.depth = d.astype(np.float32)
            if self.K is None:
                msg = 'frame has depth but no intrinsics; provide camera_info (K) or drop the depth'
                raise InputError(msg)
        if self.K is not None:
            K = np.asarray(self.K, dtype=np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                msg = f'intrinsics K must be a finite 3x3 matrix with positive focal lengths, got {K.tolist()}'
                raise InputError(msg)
            self.K = K
        if self.agent_mask is not None:
            m = self.agent_mask
            if m.shape != (h, w):
                msg = f'agent mask is {m.shape[1]}x{m.shape[0]} px but colour is {w}x{h} px'
                raise InputError(msg)
            if m.dtype != bool:
                self.agent_mask = m > 0
        return self


@dataclass
class DemoTracks:
    """The prepared demo: kept points' tracks and what matching needs.

    Attributes:
        tracks_2d: ``(H, n, 2) float32`` pixel positions of the kept points in each demo frame.
        tracks_3d: ``(H, n, 3) float32`` metres in the demo camera frame, or ``None`` without depth.
        visible: ``(H, n) bool`` the tracker's visibility of each kept point.
        groups: ``(n,) int`` the rigid object each point lies on (0, 1, ...), or ``None`` when the
            demo's selection did not group its points.
        first_rgb: ``(h, w, 3) uint8`` first demo frame, the appearance used for matching.
        first_agent_mask: ``(h, w) bool`` or ``None``.
        K: ``(3, 3)`` demo intrinsics or ``None``.
        first_depth: ``(h, w) float32`` metres of the first frame (NaN or 0 unknown), or ``None``; with
            ``camera_pose`` it lets the demo be seen from another calibrated camera (:mod:`p2r_ros.core.views`).
        camera_pose: ``(4, 4)`` the demo camera's optical frame in the world, or ``None`` when unknown.
        metadata: parameters, source hash, version, counts of dropped points.
    """

    tracks_2d: np.ndarray
    visible: np.ndarray
    first_rgb: np.ndarray
    tracks_3d: np.ndarray | None = None
    groups: np.ndarray | None = None
    first_agent_mask: np.ndarray | None = None
    K: np.ndarray | None = None
    first_depth: np.ndarray | None = None
    camera_pose: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        """Number of demo frames H."""
        return int(self.tracks_2d.shape[0])

    @property
    def num_points(self) -> int:
        """Number of kept points n."""
        return int(self.tracks_2d.shape[1])

    @property
    def has_3d(self) -> bool:
        return self.tracks_3d is not None

    def tracks(self, dims: int) -> np.ndarray:
        """``(H, n, dims)`` tracks in pixels (2) or metres (3)."""
        if dims == 3:
            if self.tracks_3d is None:
                msg = 'the demo has no 3-D tracks (it was prepared without depth); use point_dims 2d'
                raise InputError(msg)
            return self.tracks_3d
        return self.tracks_2d

    def goal(self, dims: int) -> np.ndarray:
        """``(n, dims)``: the kept points in the last demo frame, T_demo[H]."""
        return self.tracks(dims)[-1]


@dataclass
class EpisodeRecord:
    """What an episode produced.

    Attributes:
        rewards: ``(L,) float64`` one reward per scored frame, the last ``max_episode_frames`` (units of the
            distance: px or m).
        stamps_ns: ``(L,) int64``.
        episode_return: the sum of every frame's reward divided by their number (paper eq. 1), over the
            whole episode also when ``rewards`` holds only its last ``max_episode_frames``.
        dims: 2 or 3.
        num_points: number of matched points.
        matched_points: ``(n, 2)`` pixel positions of the demo points in the rollout's first frame.
        match_confidence: ``(n,)`` in [0, 1].
        inliers: ``(n,)`` bool, alignment inliers.
        alignment: the alignment's name and parameters.
        truncated: True when more frames came than ``max_episode_frames`` kept in the record.
        frames: the frames scored (L, or more when ``truncated``).
        limit_note: what ``max_episode_frames`` cost this episode ('' when nothing).
        rewards_limited: the limit changed rewards themselves (the sinkhorn variant's history), not only the record.
        matcher: what found the points in the first frame (:attr:`StartResult.matcher`).
    """

    rewards: np.ndarray
    stamps_ns: np.ndarray
    episode_return: float
    dims: int
    num_points: int
    matched_points: np.ndarray
    match_confidence: np.ndarray
    inliers: np.ndarray
    alignment: dict[str, Any]
    truncated: bool = False
    frames: int = 0
    limit_note: str = ''
    rewards_limited: bool = False
    matcher: str = ''
