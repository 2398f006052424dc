"""The live reward node ``p2r_reward``: camera topics in, one Float32 reward per frame out.

A thin adapter over :class:`p2r_ros.core.EpisodeScorer` (the offline rescorer uses the same
object, so both give the same rewards for the same frames). Callbacks only hand messages to a
:class:`~p2r_ros.io.sync.StampSynchronizer` and a bounded queue; one worker thread converts and
scores frames; when frames come faster than they are scored the oldest waiting frame is dropped
and counted. See ``msg_docs/`` for the interface.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from p2r_ros.config import ALL_SPECS, NODE_PARAMETERS, SCORER_PARAMETERS, ParamSpec, node_config, scorer_config
from p2r_ros.core import cvthreads
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.types import Frame
from p2r_ros.errors import P2RError
from p2r_ros.io import images
from p2r_ros.io.bag import BagTopics
from p2r_ros.io.demo_source import load_demo
from p2r_ros.io.sync import StampSynchronizer, SyncedGroup

NODE_NAME = 'p2r_reward'
SWITCH_INTERVAL_S = 0.0005  # the GIL switch interval of the node process
#: Topics and services, relative or private so that remapping works (documented in msg_docs/).
SUBSCRIPTIONS = {
    'color/image_raw': 'sensor_msgs/msg/Image',
    'depth/image_raw': 'sensor_msgs/msg/Image',
    'color/camera_info': 'sensor_msgs/msg/CameraInfo',
    'agent_mask': 'sensor_msgs/msg/Image',
}
PUBLICATIONS = {
    '~/reward': 'std_msgs/msg/Float32',
    '~/episode_return': 'std_msgs/msg/Float32',
    '~/debug_image': 'sensor_msgs/msg/Image',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
SERVICES = {
    '~/start_episode': 'std_srvs/srv/Trigger',
    '~/end_episode': 'std_srvs/srv/Trigger',
}


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    text = spec.description + (f' [{spec.unit}]' if spec.unit else '')
    d = ParameterDescriptor(description=text)
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if spec.kind is int and (spec.low is not None or spec.high is not None):
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif spec.kind is float and (spec.low is not None or spec.high is not None):
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                                     step=0.0)]
    return d


class RewardNode(Node):
    """ROS 2 adapter: topics and services around one :class:`EpisodeScorer`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in SCORER_PARAMETERS + NODE_PARAMETERS:
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        values = {s.name: self.get_parameter(s.name).value for s in SCORER_PARAMETERS + NODE_PARAMETERS}
        self._lock = threading.RLock()
        self.scorer_cfg = scorer_config({k: values[k] for k in (s.name for s in SCORER_PARAMETERS)})
        self.node_cfg = node_config({k: values[k] for k in (s.name for s in NODE_PARAMETERS)})
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.scorer: EpisodeScorer | None = None
        self.demo_status = 'not loaded'
        self.demo_error = ''
        self._demo_generation = 0
        self._K: np.ndarray | None = None
        self._latest: SyncedGroup | None = None
        self._latest_frame_error = ''
        self._episode_frames_rejected = 0
        self._episode_last_error = ''
        self._episode_first_stamp = -1
        self.counters = {'frames_in': 0, 'frames_processed': 0, 'frames_dropped': 0, 'frames_rejected': 0,
                         'episodes': 0}
        self._latencies: deque[float] = deque(maxlen=300)
        self._queue: deque[SyncedGroup] = deque()
        self._queue_cv = threading.Condition()
        self._busy = False
        self._stop = False

        cfg = self.node_cfg
        self.sync = StampSynchronizer(
            need_depth=cfg.use_depth, need_mask=cfg.use_agent_mask_topic,
            tolerance_ns=int(cfg.sync_tolerance_s * 1e9), timeout_ns=int(cfg.sync_timeout_s * 1e9))
        qos = qos_profile_sensor_data
        # Images arrive serialized (raw=True) and are read in place by images.image_from_cdr: rclpy's
        # deserialisation would copy every pixel buffer into Python objects on the executor thread.
        self.create_subscription(Image, 'color/image_raw', self._on_color, qos, raw=True)
        self.create_subscription(CameraInfo, 'color/camera_info', self._on_info, qos)
        if cfg.use_depth:
            self.create_subscription(Image, 'depth/image_raw', self._on_depth, qos, raw=True)
        if cfg.use_agent_mask_topic:
            self.create_subscription(Image, 'agent_mask', self._on_mask, qos, raw=True)
        out_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.reward_pub = self.create_publisher(Float32, '~/reward', out_qos)
        self.return_pub = self.create_publisher(Float32, '~/episode_return', QoSProfile(depth=10))
        self.debug_pub = self.create_publisher(Image, '~/debug_image', 2) if cfg.publish_debug_image else None
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_service(Trigger, '~/start_episode', self._on_start)
        self.create_service(Trigger, '~/end_episode', self._on_end)
        self.create_timer(cfg.diagnostics_period_s, self._publish_diagnostics)
        self.create_timer(0.05, self._poll_sync)
        self._worker = threading.Thread(target=self._work, name='p2r_worker', daemon=True)
        self._worker.start()
        self._load_demo_async()

    # -- parameters and demo ---------------------------------------------------------------------
    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        changes = {}
        for p in params:
            spec = ALL_SPECS.get(p.name)
            if spec is None:
                continue
            try:
                changes[p.name] = spec.validate(p.value)
            except P2RError as err:
                return SetParametersResult(successful=False, reason=str(err))
        scorer_changes = {k: v for k, v in changes.items() if any(s.name == k for s in SCORER_PARAMETERS)}
        demo_change = 'demo_path' in changes or any(k.startswith('demo_') for k in changes)
        with self._lock:
            active = self.scorer is not None and self.scorer.active
            if active and (scorer_changes or demo_change):
                return SetParametersResult(successful=False, reason=(
                    'an episode is running; call ~/end_episode before changing the demo or the scorer'))
            node_only = set(changes) - set(scorer_changes) - {k for k in changes if k.startswith('demo_')}
            restart_needed = node_only & {'use_depth', 'use_agent_mask_topic', 'publish_debug_image',
                                          'diagnostics_period_s'}
            if restart_needed:
                return SetParametersResult(successful=False, reason=(
                    f'{", ".join(sorted(restart_needed))} take effect only at start-up; restart the node'))
            if scorer_changes:
                merged = {**{s.name: getattr(self.scorer_cfg, s.name) for s in SCORER_PARAMETERS}, **scorer_changes}
                self.scorer_cfg = scorer_config(merged)
            if set(changes) & {'sync_tolerance_s', 'sync_timeout_s', 'frame_queue_size'} or demo_change:
                merged = {**{s.name: getattr(self.node_cfg, s.name) for s in NODE_PARAMETERS},
                          **{k: v for k, v in changes.items() if k not in scorer_changes}}
                self.node_cfg = node_config(merged)
                self.sync.tolerance_ns = int(self.node_cfg.sync_tolerance_s * 1e9)
                self.sync.timeout_ns = int(self.node_cfg.sync_timeout_s * 1e9)
        if scorer_changes or demo_change:
            self._load_demo_async()
        return SetParametersResult(successful=True)

    def _load_demo_async(self) -> None:
        with self._lock:
            self._demo_generation += 1
            generation = self._demo_generation
            self.scorer = None
            cfg, ncfg = self.scorer_cfg, self.node_cfg
            if not ncfg.demo_path:
                self.demo_status = 'failed'
                self.demo_error = 'demo_path is empty; set it to a prepared .npz, a bag or a video'
                self.get_logger().error(self.demo_error)
                return
            self.demo_status = 'loading'
        threading.Thread(target=self._load_demo, args=(generation, cfg, ncfg), daemon=True).start()

    def _load_demo(self, generation: int, cfg: Any, ncfg: Any) -> None:
        t0 = time.monotonic()
        topics = BagTopics(color=ncfg.demo_color_topic, depth=ncfg.demo_depth_topic,
                           camera_info=ncfg.demo_camera_info_topic, agent_mask=ncfg.demo_agent_mask_topic)
        try:
            demo = load_demo(Path(ncfg.demo_path), cfg, topics, tolerance_s=ncfg.sync_tolerance_s)
            scorer = EpisodeScorer(demo, cfg)
            scorer.warm_up()  # the first episode start then matches at its usual speed
        except P2RError as err:
            with self._lock:
                if generation == self._demo_generation:
                    self.demo_status, self.demo_error = 'failed', str(err)
            self.get_logger().error(f'demo failed to load: {err}')
            return
        with self._lock:
            if generation != self._demo_generation:
                return
            self.scorer = scorer
            self.demo_status, self.demo_error = 'ready', ''
        self.get_logger().info(
            f'demo {ncfg.demo_path} ready: {demo.num_points} points, {demo.length} frames, '
            f'{"3-D" if demo.has_3d else "2-D"}, in {time.monotonic() - t0:.2f} s')

    # -- subscriptions (short: hand over and return) ------------------------------------------------
    def _now_ns(self) -> int:
        return time.monotonic_ns()

    def _enqueue(self, groups: list[SyncedGroup]) -> None:
        if not groups:
            return
        with self._queue_cv:
            for g in groups:
                if len(self._queue) >= self.node_cfg.frame_queue_size:
                    self._queue.popleft()
                    self.counters['frames_dropped'] += 1
                self._queue.append(g)
            self._queue_cv.notify()

    def _parse(self, raw: bytes, topic: str) -> images.RawImage | None:
        try:
            return images.image_from_cdr(raw, topic)
        except P2RError as err:
            self.counters['frames_rejected'] += 1
            self._latest_frame_error = str(err)
            self.get_logger().warning(f'message dropped: {err}', throttle_duration_sec=2.0)
            return None

    def _on_color(self, raw: bytes) -> None:
        self.counters['frames_in'] += 1
        msg = self._parse(raw, 'color/image_raw')
        if msg is not None:
            self._enqueue(self.sync.add_color(msg.stamp_ns, msg, self._now_ns()))

    def _on_depth(self, raw: bytes) -> None:
        msg = self._parse(raw, 'depth/image_raw')
        if msg is not None:
            self._enqueue(self.sync.add_depth(msg.stamp_ns, msg, self._now_ns()))

    def _on_mask(self, raw: bytes) -> None:
        msg = self._parse(raw, 'agent_mask')
        if msg is not None:
            self._enqueue(self.sync.add_mask(msg.stamp_ns, msg, self._now_ns()))

    def _on_info(self, msg: CameraInfo) -> None:
        try:
            self._K = images.camera_info_to_K(msg, 'color/camera_info')
        except P2RError as err:
            self._latest_frame_error = str(err)

    def _poll_sync(self) -> None:
        self._enqueue(self.sync.poll(self._now_ns()))

    # -- conversion and scoring -------------------------------------------------------------------
    def _to_frame(self, g: SyncedGroup) -> Frame:
        rgb = images.color_to_rgb(g.color, 'color/image_raw')
        depth = images.depth_to_metres(g.depth, 'depth/image_raw') if g.depth is not None else None
        mask = images.mask_to_bool(g.mask, 'agent_mask') if g.mask is not None else None
        if depth is not None and self._K is None:
            if self.scorer_cfg.point_dims == '2d':
                depth = None  # 2-D points do not use depth: no intrinsics needed
            else:
                msg = ('depth is on but no camera_info has been received on color/camera_info; publish '
                       'camera_info, set point_dims to 2d, or set use_depth to false')
                raise P2RError(msg)
        return Frame(rgb=rgb, depth=depth, K=self._K if depth is not None else None, agent_mask=mask,
                     stamp_ns=g.stamp_ns).validated()

    def _work(self) -> None:
        while True:
            with self._queue_cv:
                while not self._queue and not self._stop:
                    self._queue_cv.wait(0.1)
                if self._stop:
                    return
                group = self._queue.popleft()
                self._busy = True
            try:
                self._process(group)
            except Exception as err:  # never let the worker die
                self.get_logger().error(f'unexpected error while scoring a frame: {err!r}')
            finally:
                with self._queue_cv:
                    self._busy = False
                    self._queue_cv.notify_all()

    def _process(self, group: SyncedGroup) -> None:
        with self._lock:
            self._latest = group
            scorer = self.scorer
            if scorer is None or not scorer.active:
                return
            if group.stamp_ns <= self._episode_first_stamp:
                self.counters['frames_rejected'] += 1
                self._episode_frames_rejected += 1
                self._episode_last_error = ('a frame is stamped no later than the episode\'s first frame; '
                                            'was the camera clock reset?')
                return
            try:
                frame = self._to_frame(group)
                reward = scorer.step(frame)
            except P2RError as err:
                self.counters['frames_rejected'] += 1
                self._episode_frames_rejected += 1
                self._episode_last_error = str(err)
                self.get_logger().warning(f'frame rejected: {err}', throttle_duration_sec=2.0)
                return
            self.counters['frames_processed'] += 1
            self._publish_reward(reward, group, frame, scorer)

    def _publish_reward(self, reward: float, group: SyncedGroup, frame: Frame, scorer: EpisodeScorer) -> None:
        self.reward_pub.publish(Float32(data=float(reward)))
        self._latencies.append((self._now_ns() - group.received_ns) / 1e6)
        if self.debug_pub is not None:
            self.debug_pub.publish(self._debug_image(frame, scorer))

    def _debug_image(self, frame: Frame, scorer: EpisodeScorer) -> Image:
        import cv2

        img = frame.rgb.copy()
        for (u, v), vis in zip(scorer.points_2d, scorer.visible):
            cv2.circle(img, (int(round(u)), int(round(v))), 2, (0, 255, 0) if vis else (255, 160, 0), -1)
        msg = Image()
        msg.header.stamp.sec = int(frame.stamp_ns // 1_000_000_000)
        msg.header.stamp.nanosec = int(frame.stamp_ns % 1_000_000_000)
        f = images.image_fields(img, 'rgb8')
        msg.height, msg.width, msg.encoding = f['height'], f['width'], f['encoding']
        msg.is_bigendian, msg.step, msg.data = f['is_bigendian'], f['step'], f['data']
        return msg

    # -- services ------------------------------------------------------------------------------
    def _demo_problem(self) -> str:
        if self.demo_status == 'loading':
            return 'the demo is still loading; try again in a moment'
        if self.demo_status == 'failed':
            return f'the demo failed to load: {self.demo_error}'
        return ''

    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = False
        with self._lock:
            problem = self._demo_problem()
            if problem:
                response.message = problem
                return response
            scorer = self.scorer
            if scorer.active:
                response.message = 'an episode is already running; call ~/end_episode first'
                return response
            group = self._latest
            if group is None:
                group = self._queue_pending_group()
            max_age = self.node_cfg.max_frame_age_s
            if group is not None and (self._now_ns() - group.received_ns) / 1e9 > max_age:
                age = (self._now_ns() - group.received_ns) / 1e9
                response.message = (f'the newest camera frame arrived {age:.1f} s ago (more than max_frame_age_s = '
                                    f'{max_age:g} s); is the camera still publishing?')
                return response
            if group is None:
                response.message = ('no camera frame received yet on color/image_raw'
                                    + (' (with depth/image_raw)' if self.node_cfg.use_depth else '')
                                    + (' (with agent_mask)' if self.node_cfg.use_agent_mask_topic else '')
                                    + '; check the camera topics and remappings, then call again'
                                    + (f' (last problem: {self._latest_frame_error})' if self._latest_frame_error else ''))
                return response
            try:
                frame = self._to_frame(group)
                t0 = time.monotonic()
                start = scorer.start(frame)
                start_ms = (time.monotonic() - t0) * 1e3
            except P2RError as err:
                response.message = f'cannot start the episode: {err}'
                return response
            self._episode_first_stamp = group.stamp_ns
            self._episode_frames_rejected = 0
            self._episode_last_error = ''
            self.counters['frames_processed'] += 1
            self.counters['episodes'] += 1
            self._publish_reward(start.reward, group, frame, scorer)
        response.success = True
        response.message = (f'episode started on the frame stamped {group.stamp_ns / 1e9:.3f} s: '
                            f'{int(start.alignment.inliers.sum())}/{len(start.matched_points)} points matched, '
                            f'{start.dims}-D, {start.alignment.kind}, in {start_ms:.0f} ms')
        return response

    def _queue_pending_group(self) -> SyncedGroup | None:
        with self._queue_cv:
            return self._queue[-1] if self._queue else None

    def _on_end(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = False
        with self._lock:
            if self.scorer is None or not self.scorer.active:
                response.message = 'no episode is running; call ~/start_episode first'
                return response
        self._drain_queue(timeout_s=2.0)
        with self._lock:
            scorer = self.scorer
            if scorer is None or not scorer.active:
                response.message = 'no episode is running; call ~/start_episode first'
                return response
            record = scorer.end()
            self._episode_first_stamp = -1
            self._latest = None  # the next episode starts on a frame that arrives after this one ended
            rejected, last_error = self._episode_frames_rejected, self._episode_last_error
        self.return_pub.publish(Float32(data=float(record.episode_return)))
        response.success = True
        response.message = f'episode return {record.episode_return:.6f} over {len(record.rewards)} frames'
        if rejected:
            response.message += f'; {rejected} frame(s) were rejected (last: {last_error})'
        return response

    def _drain_queue(self, timeout_s: float) -> None:
        """Wait until frames that were already queued are scored, so an episode keeps all its frames."""
        deadline = time.monotonic() + timeout_s
        with self._queue_cv:
            while (self._queue or self._busy) and time.monotonic() < deadline:
                self._queue_cv.wait(0.02)

    # -- diagnostics ------------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        lat = np.array(self._latencies) if self._latencies else np.zeros(1)
        with self._lock:
            scorer = self.scorer
            active = scorer is not None and scorer.active
            live = int(scorer.visible.sum()) if active else 0
        status = DiagnosticStatus(name=f'{self.get_name()}: reward pipeline', hardware_id='p2r_ros')
        if self.demo_status == 'failed':
            status.level, status.message = DiagnosticStatus.ERROR, self.demo_error
        elif self.demo_status == 'loading':
            status.level, status.message = DiagnosticStatus.WARN, 'demo loading'
        else:
            status.level = DiagnosticStatus.OK
            status.message = 'episode running' if active else 'idle'
        values = {**self.counters, 'frames_dropped_unpaired': self.sync.dropped_unpaired,
                  'live_points': live, 'episode_active': active, 'demo_status': self.demo_status,
                  'latency_ms_p50': float(np.percentile(lat, 50)), 'latency_ms_p99': float(np.percentile(lat, 99))}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(arr)

    def destroy_node(self) -> None:
        with self._queue_cv:
            self._stop = True
            self._queue_cv.notify_all()
        self._worker.join(timeout=2.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    # The executor thread (receiving images) and the worker (scoring) share the GIL; a shorter
    # switch interval than Python's 5 ms lets received images through sooner (docs/performance.md).
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    cvthreads.single_threaded()  # per-frame OpenCV calls are faster without its thread pool
    rclpy.init(args=args)
    node = None
    try:
        node = RewardNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except P2RError as err:
        print(f'reward_node: {err}', file=sys.stderr)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
