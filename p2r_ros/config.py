"""One source of truth for every tunable of p2r_ros.

:data:`SCORER_PARAMETERS` lists the options of the reward pipeline (:class:`ScorerConfig`), and
:data:`NODE_PARAMETERS` the options of the live node only. The node declares exactly these as ROS
parameters (with description and range), the CLIs read the same names from the node's YAML
file (``--config``), and a test checks that ``msg_docs/`` documents each of them. The choice lists
come from the registries of the backends (the factory tables of :mod:`p2r_ros.core`), so a backend
added there is a valid choice here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from p2r_ros.backends.dinov2 import ARCHS as DINOV2_ARCHS
from p2r_ros.core.align import ALIGNMENTS
from p2r_ros.core.episode import POINT_DIMS
from p2r_ros.core.match import matcher_names
from p2r_ros.core.reward import REWARD_CLASSES
from p2r_ros.core.track import tracker_names
from p2r_ros.errors import ConfigError
from p2r_ros.io.bag import CameraTopics
from p2r_ros.io.presets import CAMERA_CHOICES
from p2r_ros.io.sync import DEFAULT_TOLERANCE_S

TRACKERS = tracker_names()
MATCHERS = matcher_names()
REWARDS = tuple(REWARD_CLASSES)
POINT_SELECTIONS = ('rigid', 'motion')
OBJECT_TRACKERS = ('none', 'icp')
#: The live node's transports per stream (image_transport's names; its subtopic is the name after the topic).
COLOR_TRANSPORTS = ('raw', 'compressed')
DEPTH_TRANSPORTS = ('raw', 'compressedDepth')
#: When a change made at run time (``ros2 param set``) takes effect.
NOW, NEXT_EPISODE = 'now', 'next_episode'


@dataclass(frozen=True)
class ParamSpec:
    """A tunable: its name, default, meaning, the range or choices it may take, and when a change applies.

    ``applies``: :data:`NOW`, or :data:`NEXT_EPISODE` (a change made while an episode runs waits for its end;
    one made between episodes applies before the next starts).
    """

    name: str
    default: Any
    description: str
    choices: tuple[str, ...] | None = None
    low: float | None = None
    high: float | None = None
    unit: str = ''
    applies: str = NEXT_EPISODE

    @property
    def kind(self) -> type:
        return type(self.default)

    def validate(self, value: Any) -> Any:
        """Return ``value`` coerced to this parameter's type, or raise :class:`ConfigError`."""
        kind = self.kind
        if kind is bool:
            if not isinstance(value, bool):
                msg = f'parameter {self.name!r} must be true or false, got {value!r}'
                raise ConfigError(msg)
            return value
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                if isinstance(value, float) and value.is_integer():
                    value = int(value)
                else:
                    msg = f'parameter {self.name!r} must be an integer, got {value!r}'
                    raise ConfigError(msg)
        elif kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                msg = f'parameter {self.name!r} must be a number, got {value!r}'
                raise ConfigError(msg)
            value = float(value)
            if value != value:  # NaN
                msg = f'parameter {self.name!r} must be a number, got NaN'
                raise ConfigError(msg)
        elif kind is str:
            if not isinstance(value, str):
                msg = f'parameter {self.name!r} must be a string, got {value!r}'
                raise ConfigError(msg)
        if self.choices is not None and value not in self.choices:
            msg = f'parameter {self.name!r} must be one of {", ".join(self.choices)}; got {value!r}'
            raise ConfigError(msg)
        if self.low is not None and value < self.low:
            msg = f'parameter {self.name!r} must be >= {self.low:g}, got {value!r}'
            raise ConfigError(msg)
        if self.high is not None and value > self.high:
            msg = f'parameter {self.name!r} must be <= {self.high:g}, got {value!r}'
            raise ConfigError(msg)
        return value


SCORER_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec('grid_size', 32, 'Seeds an N x N grid of points on the first demo frame (the paper uses 20; 32 '
              'measured better at 128x128, docs/benchmarks.md).', low=2, high=100),
    ParamSpec('tracker', 'lk', 'Point tracker backend.', choices=TRACKERS),
    ParamSpec('object_tracker', 'icp', 'RGB-D frames: icp tracks the points of each demo object (the rigid and the '
              'departure selections group them) as one rigid body, fitted to the depth image by point-to-plane ICP '
              '(p2r_ros.core.objtrack), in the demo and in the rollouts (which then read their depth, also for 2-D '
              'points, where the demo knows its objects); other points, and frames without depth, stay with the '
              'tracker. none: the tracker alone, the fast option (the node sustains 200 Hz at 640x480 RGB-D against 60 '
              'Hz, docs/performance.md; it ranks a little lower on tiers A, D and K, docs/benchmark_findings.md).', choices=OBJECT_TRACKERS),
    ParamSpec('object_model_radius', 1.0, 'object_tracker icp: an object\'s model is its surface within this many '
              'seed-grid steps of its points in the first frame. 0.5 takes in less of what lies around a small '
              'part and tracks the oracle\'s points better, but not the demo\'s kept points, and ranks no better '
              '(docs/benchmark_findings.md).', low=0.1, high=4.0, unit='grid steps'),
    ParamSpec('object_model_margin', 4.0, 'object_tracker icp: ... and within this many seed-grid steps of the '
              'convex hull of its points, so that it takes in less of what lies around the object (a door\'s '
              'frame, a drawer\'s cabinet), which holds the fit back; at or above object_model_radius the hull '
              'adds nothing. 0.25 tracks tier D\'s objects better, but ranks no better (docs/benchmark_findings.md).',
              low=0.0, high=4.0, unit='grid steps'),
    ParamSpec('object_model_growth', False, 'object_tracker icp: the model takes in the surface that comes into '
              'view as its object moves (a door\'s edge as its face turns away, a drawer\'s sides as it opens): '
              'pixels next to it, continuous with it in depth, that have moved 2 cm with the fit and left their '
              'first pixel. It needs object_model_margin (0.25) to move the door at all (docs/benchmark_findings.md).'),
    ParamSpec('object_model_widen', True, 'object_tracker icp: a model of fewer than 100 points (its object\'s points '
              'bunched on a small part, as on a drawer\'s handle at 128 px) is widened a pixel at a time, radius and '
              'margin together, up to twice the radius, so that its fit still holds with most of it covered. On '
              'tier A it takes the drawer\'s ranking from 0.18 to 0.61 (episode Spearman); no model of tier D is '
              'that small (docs/benchmark_findings.md).'),
    ParamSpec('object_goal_check', False, 'object_tracker icp, a demo\'s rigid objects: where the fit puts an '
              'object\'s points, in the demo\'s last frame, on no object that the demo played backward finds, the '
              'rigid selection\'s motion (which passed that check) keeps their tracks, and the rollouts leave the '
              'object to the point tracker. With rigid_draws 4 it mends tier A\'s door goal (40 -> 11 px); with one '
              'draw it changes only tier A\'s drawer, a little worse (docs/benchmark_findings.md), so it is off.'),
    ParamSpec('matcher', 'sift', 'Demo-to-rollout correspondence backend (sift measured best across the '
              'appearance gap, docs/benchmark_findings.md).', choices=MATCHERS),
    ParamSpec('cross_view_matcher', 'descriptors', 'The matcher where the demo\'s camera is not the rollout\'s and '
              'the demo could not be moved into its view (no poses): the colour frame_ids differ, or the poses '
              'farther apart than view_warp_min_deg or view_warp_min_m. descriptors measured best there (tier B '
              'without poses, docs/benchmark_findings.md; it needs torch); same uses matcher.',
              choices=MATCHERS + ('same',)),
    ParamSpec('view_warp', 'auto', 'Calibrated cameras: auto moves the demo into the rollout camera\'s view before '
              'matching when both camera poses are known and the cameras differ by more than view_warp_min_deg or '
              'view_warp_min_m (below that the matcher copes and follows objects the scene moved: measured on tiers '
              'B and D, docs/benchmark_findings.md); always does so for any difference; off never. The demo needs '
              'depth; the rollout its camera_info and pose (/tf_static in a bag, the camera_pose topic live).',
              choices=('auto', 'always', 'off')),
    ParamSpec('view_warp_min_deg', 10.0, 'view_warp auto: the rotation between the two cameras above which the demo '
              'is moved into the rollout\'s view.', low=0.0, high=180.0, unit='deg'),
    ParamSpec('view_warp_min_m', 0.05, 'view_warp auto: the distance between the two cameras above which the demo is '
              'moved into the rollout\'s view.', low=0.0, high=100.0, unit='m'),
    ParamSpec('view_match', 'geometry', 'With the demo moved into the rollout\'s view (view_warp): geometry takes its '
              'points where the calibrated cameras put them; matcher runs the matcher on the moved demo '
              '(measured on tier B: docs/benchmark_findings.md).', choices=('geometry', 'matcher')),
    ParamSpec('alignment', 'auto', 'Rollout-to-demo alignment: auto picks similarity3d for 3-D points '
              'and translation2d for 2-D points.', choices=ALIGNMENTS),
    ParamSpec('reward', 'goal_distance', 'Reward formula: the paper\'s goal distance (eq. 1) or an '
              'ablation variant.', choices=REWARDS),
    ParamSpec('point_dims', '2d', 'Point dimension of the reward: 2d scores in pixels, and reads the rollout\'s '
              'depth only to fit the demo\'s objects to it (object_placement at the start, object_tracker icp) '
              '(measured best on the benchmark, tiers A and D: docs/benchmark_findings.md); auto uses 3-D when '
              'both demo and rollout have depth and intrinsics, else 2-D; 3d refuses frames without them. A '
              'demo\'s depth, where it has it, still chooses its points (point_selection).',
              choices=POINT_DIMS),
    ParamSpec('use_agent_mask', True, 'Use the demo\'s agent masks where it has them: drop demo points on the '
              'agent in the first frame, and take the agent covering a demo point for occlusion (the '
              'motion-onset heuristic applies with or without masks). Rollouts never need masks.'),
    ParamSpec('point_selection', 'rigid', 'How demo points are chosen: rigid keeps the points on the objects '
              'that move rigidly in 3-D, each checked against the demo played backward (RGB-D demos); where it '
              'finds none, and with motion, tracks that move and are not the agent\'s are kept '
              '(docs/benchmark_findings.md).', choices=POINT_SELECTIONS),
    ParamSpec('departure_check', False, 'RGB-D demos, where the rigid selection keeps nothing: keep only the moving '
              'points whose surface the depth shows leaving their first-frame pixel (something farther comes into '
              'view there), so that a still background point the tracker drags along never passes, with dense '
              'seeds wherever the depth shows that (a part that moves a few pixels under the gripper); where fewer '
              'than 3 pass, the motion selection as it is. Its points lie on the moved objects far more often, and '
              'rank worse end to end, because the trackers cannot follow a part the gripper covers '
              '(docs/benchmark_findings.md), so it is off by default.'),
    ParamSpec('rigid_draws', 1, 'RGB-D demos: the rigid selection\'s search for moving objects (a RANSAC) is drawn '
              'again with a new random seed, on the same tracks, while it keeps nothing, up to this many times; an '
              'object passes the backward check when the demo played backward finds it in any of as many draws. '
              'Whether one draw finds an object that the arm covered for a while is luck. With 4 the kept points lie '
              'on the moved objects more often (tiers A and D), and tier A and the bundled door rank worse, because '
              'the trackers do not follow the door\'s face (docs/benchmark_findings.md), so 1 is the default. A draw '
              'costs a search, not a tracking.', low=1, high=64),
    ParamSpec('max_demo_points', 48, 'The rigid selection keeps at most this many points per object, spread '
              'over it (more cost more tracking per rollout frame).', low=3, high=10000),
    ParamSpec('rigid_filter', True, 'Keep the rollout\'s points to the motion of the demo object they lie on '
              '(rigid in 3-D, affine in the image for 2-D points; fitted each frame to the points tracked well), '
              'and track lost points on from there. Needs a demo whose points know their objects '
              '(point_selection rigid).'),
    ParamSpec('object_placement', True, 'At an episode\'s start, where demo and rollout have depth (one camera): '
              'each demo object is found in the rollout\'s first frame by its colours and fitted to the depth '
              '(ICP), and its matched points are put where that pose puts them. Needs a demo whose points know '
              'their objects (point_selection rigid). The live node then pairs depth with colour, in 2-D too. '
              'Measured on tiers A, D and K: docs/benchmark_findings.md.'),
    ParamSpec('object_placement_radius', 3.0, 'object_placement: the object\'s model and template are its '
              'demo surface within this many seed-grid steps of its points.', low=0.25, high=16.0),
    ParamSpec('rigid_filter_threshold_m', 0.02, 'A tracked point farther than this from its object\'s fitted '
              'motion is taken for lost (dragged off, hidden, or in a depth hole).', low=0.001, high=1.0,
              unit='m'),
    ParamSpec('rigid_filter_threshold_px', 3.0, 'The same for 2-D points: farther than this from the fitted '
              'image motion is lost.', low=0.1, high=1000.0, unit='px'),
    ParamSpec('depth_tolerance_m', 0.005, 'Depth agreement: a surface seen within this (plus '
              'depth_tolerance_fraction of the depth) of where a point should be is that point.', low=0.0,
              high=1.0, unit='m'),
    ParamSpec('depth_tolerance_fraction', 0.005, 'The part of the depth agreement that grows with depth.',
              low=0.0, high=1.0),
    ParamSpec('agent_occlusion', False, 'The LK tracker hides points on or near the agent mask and moves them '
              'with their neighbours (measured worse on the benchmark, so off by default).'),
    ParamSpec('undistort', True, 'Remove the lens distortion that camera_info gives (plumb_bob, rational_polynomial, '
              'equidistant) from every frame, colour, depth and mask, before it is scored, as image_proc\'s rectify '
              'does (K stays); an unknown model with non-zero coefficients is refused.'),
    ParamSpec('depth_occlusion', False, 'With depth: a tracked point whose surface is suddenly nearer the camera (an '
              'arm passing over it) is hidden and held where it was, instead of dragged along (lk and ptrack; cotracker, whose '
              'chunks lag the frames, is not gated).'),
    ParamSpec('depth_occlusion_m', 0.03, 'depth_occlusion: a surface this much nearer than the point (plus '
              'depth_occlusion_fraction of its depth) covers it.', low=0.001, high=1.0, unit='m'),
    ParamSpec('depth_occlusion_fraction', 0.02, 'The part of depth_occlusion_m that grows with depth.', low=0.0,
              high=1.0),
    ParamSpec('agent_mask_dilate_px', 2, 'Grows the agent mask by this many pixels.', low=0, high=50,
              unit='px'),
    ParamSpec('min_motion_px', 2.0, 'A demo track whose largest displacement from its start is below '
              'this is stationary and dropped.', low=0.0, high=1000.0, unit='px'),
    ParamSpec('min_motion_fraction', 0.25, 'A demo track is also dropped when its displacement is below '
              'this fraction of the 90th-percentile displacement of all tracks.', low=0.0, high=1.0),
    ParamSpec('agent_heuristic_fraction', 0.2, 'Without masks: a track that already moves in this first '
              'fraction of the demo is taken for the agent.', low=0.0, high=1.0),
    ParamSpec('lk_window_px', 9, 'Lucas-Kanade window side.', low=5, high=101, unit='px'),
    ParamSpec('lk_levels', 2, 'Lucas-Kanade pyramid levels.', low=0, high=8),
    ParamSpec('lk_fb_threshold_px', 1.0, 'Forward-backward error above which a point is marked not '
              'visible.', low=0.01, high=100.0, unit='px'),
    ParamSpec('match_patch_px', 15, 'Patch side used by the ncc matcher for local refinement.', low=5,
              high=101, unit='px'),
    ParamSpec('match_search_px', 6, 'Radius of the local refinement search of the ncc matcher.', low=0,
              high=200, unit='px'),
    ParamSpec('sift_upscale_px', 256, 'The sift matcher upscales first frames smaller than this (longer side) '
              'to it: more keypoints on small images, at a cost per episode start; 0 never upscales.',
              low=0, high=4096, unit='px'),
    ParamSpec('ransac_threshold_m', 0.03, 'Inlier distance of the robust 3-D similarity fit.', low=1e-4,
              high=10.0, unit='m'),
    ParamSpec('ransac_threshold_px', 6.0, 'Inlier distance of the robust 2-D translation fit.', low=0.1,
              high=1000.0, unit='px'),
    ParamSpec('min_depth_m', 0.05, 'Depth values below this are invalid; it must stay below max_depth_m (a set that '
              'would put it above is refused: move both in one atomic set, or the one that keeps them in order first).', low=0.0, high=100.0, unit='m'),
    ParamSpec('max_depth_m', 10.0, 'Depth values above this are invalid.', low=0.01, high=1000.0,
              unit='m'),
    ParamSpec('max_episode_frames', 5000, 'Bound on the per-episode history: the episode record keeps the last '
              'this many rewards, and the sinkhorn variant transports over the last this many frames. The episode '
              'return covers every frame however long the episode; a longer episode is reported (the end answer, '
              'the log, /diagnostics).', low=10, high=1000000),
    ParamSpec('sinkhorn_epsilon', 0.05, 'Entropic regularisation of the sinkhorn variant, relative to '
              'the mean cost.', low=1e-4, high=10.0),
    ParamSpec('device', 'auto', 'Torch device of learned backends: auto, cpu or cuda[:N].'),
    ParamSpec('dinov2_arch', 'vits14', 'DINOv2 architecture of the dinov2 matcher.',
              choices=tuple(DINOV2_ARCHS)),
    ParamSpec('dinov2_checkpoint', '', 'Path to an official DINOv2 checkpoint (dinov2_vits14_pretrain.pth); '
              'empty looks in the torch hub cache.'),
    ParamSpec('descriptors_weights', '', 'Weights of the descriptors matcher (written by p2r-train descriptors); empty '
              'uses the ones shipped in the package (p2r_ros/weights/descriptors.pt).'),
    ParamSpec('descriptor_input_px', 0, 'The descriptors matcher resizes first frames to this longer side before its '
              'network; 0 takes the training size stored with the weights.', low=0, high=2048, unit='px'),
    ParamSpec('descriptor_consensus', True, 'The descriptors matcher moves each point with a similarity fitted to the '
              'matches of the pixels around it (off: each point\'s own nearest descriptor; measured on tier B, '
              'docs/benchmark_findings.md).'),
    ParamSpec('cotracker_repo', '', 'Local clone of facebookresearch/co-tracker used through torch.hub.'),
    ParamSpec('cotracker_checkpoint', '', 'Path to the CoTracker3 online checkpoint (scaled_online.pth).'),
    ParamSpec('ptrack_weights', '', 'Weights of the ptrack tracker (written by p2r-train tracker); empty takes '
              'the ones shipped with the package.'),
    ParamSpec('ptrack_motion', 'lk', 'Where the ptrack tracker takes a visible point\'s position from: lk '
              '(Lucas-Kanade\'s where it passes its forward-backward check and agrees with the network within 2 px, '
              'the network\'s elsewhere; measured more precise) or net (the network\'s alone).', choices=('lk', 'net')),
    ParamSpec('ptrack_visible_threshold', 0.5, 'The ptrack tracker calls a point visible above this probability; '
              'a hidden point keeps its last visible position.', low=0.0, high=1.0),
)

_BAG = CameraTopics()  # the sim recorder's topics
NODE_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec('demo_path', '', 'Demo: a prepared .npz, a rosbag2 bag or a video file. A new path is checked before '
              'the change is accepted; the demo in use stays until the new one is ready.'),
    ParamSpec('demo_color_topic', _BAG.color, 'Colour topic when demo_path is a bag.'),
    ParamSpec('demo_depth_topic', _BAG.depth, 'Depth topic when demo_path is a bag ("" for none).'),
    ParamSpec('demo_camera_info_topic', _BAG.camera_info, 'CameraInfo topic when demo_path is a bag.'),
    ParamSpec('demo_agent_mask_topic', _BAG.agent_mask, 'Agent mask topic when demo_path is a bag ("" for none).'),
    ParamSpec('camera', '', 'A camera driver\'s topic layout, read instead of the (remapped) topic names: realsense '
              '(realsense2_camera with align_depth), orbbec, zed, sim; "" keeps the topics as remapped. The table is '
              'in msg_docs/topics.md.', choices=CAMERA_CHOICES, applies=NOW),
    ParamSpec('color_transport', 'raw', 'How colour arrives, as image_transport names it: raw (sensor_msgs/Image on '
              'color/image_raw) or compressed (sensor_msgs/CompressedImage, jpeg or png, on color/image_raw/compressed, '
              'the remapped colour topic plus /compressed). Images are decoded on the worker thread.',
              choices=COLOR_TRANSPORTS, applies=NOW),
    ParamSpec('depth_transport', 'raw', 'How depth arrives: raw (sensor_msgs/Image, 16UC1 mm or 32FC1 m, on '
              'depth/image_raw) or compressedDepth (compressed_depth_image_transport\'s PNG, 16UC1 or 32FC1, on '
              'depth/image_raw/compressedDepth).', choices=DEPTH_TRANSPORTS, applies=NOW),
    ParamSpec('use_depth', True, 'Subscribe to depth/image_raw and pair it with colour and camera_info (with '
              'point_dims 2d only where the demo\'s points know their objects and object_tracker is icp or '
              'object_placement is on; off scores 2-D points on colour alone). agent_mask is subscribed only while '
              'agent_occlusion is on with the lk tracker, the one user of a rollout mask.'),
    ParamSpec('sync_tolerance_s', DEFAULT_TOLERANCE_S, 'Largest stamp difference at which depth and mask pair with a '
              'colour image.', low=0.0, high=10.0, unit='s', applies=NOW),
    ParamSpec('sync_timeout_s', 0.5, 'How long a colour image waits for its depth, mask and camera_info before it '
              'is dropped.', low=0.0, high=60.0, unit='s', applies=NOW),
    ParamSpec('max_frame_age_s', 1.0, '~/start_episode starts on the newest frame when it arrived at most this '
              'long ago (and after the last episode ended); otherwise the episode is armed and starts on the '
              'next frame.', low=0.01, high=3600.0, unit='s', applies=NOW),
    ParamSpec('preload_cross_view_matcher', False, 'Build cross_view_matcher (torch and its weights, about 300 MB) '
              'while the demo loads, so that the first episode on another camera starts at its usual speed. Off, it '
              'is built when an episode first needs it (that start takes a few seconds longer), and a node whose '
              'camera is the demo\'s never loads it.'),
    ParamSpec('start_timeout_s', 10.0, 'How long an armed episode waits for a frame it can start on before it is '
              'cancelled.', low=0.1, high=3600.0, unit='s', applies=NOW),
    ParamSpec('max_image_pixels', 4_000_000, 'Images (colour, depth, mask) of more pixels than this are refused '
              'when they arrive, before any conversion or scoring: the per-frame cost grows with the image, and a '
              '12-megapixel frame takes seconds to start an episode on. The default admits 2560x1440.', low=64,
              high=100_000_000, unit='px', applies=NOW),
    ParamSpec('frame_queue_size', 4, 'Frames waiting for the worker thread; newer frames push out older '
              'ones, which are counted as dropped. A few frames of slack absorb scheduling jitter (each '
              'dropped frame is a step without a reward); 1 keeps only the newest.', low=1, high=1000,
              applies=NOW),
    ParamSpec('publish_debug_image', False, 'Publish ~/debug_image with matched and tracked points.', applies=NOW),
    ParamSpec('diagnostics_period_s', 1.0, 'Period of /diagnostics.', low=0.1, high=60.0, unit='s', applies=NOW),
)


def _spec_map(specs: tuple[ParamSpec, ...]) -> dict[str, ParamSpec]:
    return {s.name: s for s in specs}


SCORER_SPECS = _spec_map(SCORER_PARAMETERS)
NODE_SPECS = _spec_map(NODE_PARAMETERS)
ALL_SPECS = {**SCORER_SPECS, **NODE_SPECS}


def _frozen_fields(specs: tuple[ParamSpec, ...]) -> list[tuple[str, type, Any]]:
    return [(s.name, s.kind, field(default=s.default)) for s in specs]


ScorerConfig = dataclasses.make_dataclass(
    'ScorerConfig', _frozen_fields(SCORER_PARAMETERS), frozen=True,
    namespace={'__doc__': 'The reward pipeline\'s options, validated (see SCORER_PARAMETERS).'},
)
ScorerConfig.__module__ = __name__
NodeConfig = dataclasses.make_dataclass(
    'NodeConfig', _frozen_fields(NODE_PARAMETERS), frozen=True,
    namespace={'__doc__': 'The node-only options, validated (see NODE_PARAMETERS).'},
)
NodeConfig.__module__ = __name__


def scorer_config(values: Mapping[str, Any] | None = None, **overrides: Any) -> ScorerConfig:
    """Build a validated :class:`ScorerConfig` from ``values`` (unknown keys are refused)."""
    merged = dict(values or {})
    merged.update(overrides)
    return _build(ScorerConfig, SCORER_SPECS, merged)


def node_config(values: Mapping[str, Any] | None = None) -> NodeConfig:
    """Build a validated :class:`NodeConfig` from ``values`` (unknown keys are refused)."""
    return _build(NodeConfig, NODE_SPECS, dict(values or {}))


def _build(cls: type, specs: dict[str, ParamSpec], values: dict[str, Any]) -> Any:
    unknown = sorted(set(values) - set(specs))
    if unknown:
        msg = f'unknown parameter(s) {", ".join(unknown)}; known ones are listed in msg_docs/parameters.md'
        raise ConfigError(msg)
    config = cls(**{k: specs[k].validate(v) for k, v in values.items()})
    for low, high in ORDERED:
        if hasattr(config, low) and getattr(config, low) >= getattr(config, high):
            msg = (f'parameter {low!r} ({getattr(config, low):g}) must be below {high!r} ({getattr(config, high):g}); '
                   f'set them together, or change the one that keeps them in order first')
            raise ConfigError(msg)
    return config


#: Pairs of parameters whose first must stay below the second.
ORDERED = (('min_depth_m', 'max_depth_m'),)


def split_parameters(values: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split a flat parameter mapping into scorer and node parts; unknown names are refused."""
    unknown = sorted(set(values) - set(ALL_SPECS))
    if unknown:
        msg = f'unknown parameter(s) {", ".join(unknown)}; known ones are listed in msg_docs/parameters.md'
        raise ConfigError(msg)
    scorer = {k: v for k, v in values.items() if k in SCORER_SPECS}
    node = {k: v for k, v in values.items() if k in NODE_SPECS}
    return scorer, node


def load_parameters_yaml(path: str | Path) -> dict[str, Any]:
    """Read the node's ROS 2 params file and return its flat ``ros__parameters`` mapping.

    Accepts the ROS layout (``<node name or /**>: {ros__parameters: {...}}``) and a plain mapping.
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as err:
        msg = f'cannot read config {path}: {err.strerror}; pass an existing YAML file to --config'
        raise ConfigError(msg) from err
    except yaml.YAMLError as err:
        msg = f'config {path} is not valid YAML: {err}'
        raise ConfigError(msg) from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        msg = f'config {path} must hold a mapping of parameters'
        raise ConfigError(msg)
    for value in data.values():
        if isinstance(value, dict) and 'ros__parameters' in value:
            params = value['ros__parameters'] or {}
            if not isinstance(params, dict):
                break
            return dict(params)
    if 'ros__parameters' in data:
        return dict(data['ros__parameters'] or {})
    return dict(data)


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain dict of a config dataclass (for saving next to results)."""
    return dataclasses.asdict(config)
