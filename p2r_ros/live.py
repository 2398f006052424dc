"""The live reward pipeline, ROS-free: camera messages in; rewards, answers, problems and diagnostics out.

:class:`LivePipeline` is what the node ``p2r_reward`` does, without rclpy: the node
(:mod:`p2r_ros.node`) hands it every message as it arrives and its service calls, parameter changes
and timer ticks, and publishes what comes out. It owns:

- pairing: colour with depth, mask and camera_info by stamp (:class:`p2r_ros.io.sync.StampPairer`,
  the one the bag reader uses, so live and offline pair the same frames);
- the bounded frame queue and the worker thread that converts and scores frames (when frames come
  faster than they are scored, the oldest waiting one is dropped and counted);
- the demo: loaded in the background, replaced only by one that loaded (the demo in use stays
  while a new one loads, and when it fails);
- the episode: idle, armed (it starts on the next frame) or running;
- the counters (dropped and rejected frames by cause), the last problem and its age, and
  diagnostics.

Outputs go to a :class:`Sink` (the node: publishers and its logger). Times come from ``clock``
(monotonic ns) so that tests can drive them; stamps are the messages' header stamps (ns).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from p2r_ros.config import ALL_SPECS, NEXT_EPISODE, NODE_SPECS, SCORER_SPECS, node_config, scorer_config
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.types import DemoTracks, Frame
from p2r_ros.core.views import check_pose, transform_matrix
from p2r_ros.errors import InputError, P2RError
from p2r_ros.io import images
from p2r_ros.io.bag import COMPRESSED_TYPE, IMAGE_TYPE, CameraTopics, compressed_topic
from p2r_ros.io.demo_source import check_demo_source, load_demo
from p2r_ros.io.presets import preset_topics
from p2r_ros.io.sync import DROP_CAUSES, PairedFrame, StampPairer

#: Causes under which frames are dropped (never scored, for want of time or of a companion) ...
DROPPED = (*DROP_CAUSES, 'queue_full')
#: ... and rejected (unusable): an undecodable message, an image larger than max_image_pixels, an unusable
#: camera_info or camera pose, a frame the scorer refused, a frame stamped no later than the last one the episode
#: scored.
REJECTED = ('message', 'size', 'camera_info', 'camera_pose', 'frame', 'stamp')
END_DRAIN_S = 2.0  # ~/end_episode waits at most this long for the frames already queued
WARN_PERIOD_S = 2.0  # a warning of one kind is logged at most this often; the next one counts those held back
LATENCY_WINDOW = 300  # frames in the latency percentiles of diagnostics


@dataclass(frozen=True)
class Answer:
    """A service answer: ``success`` and a message that says what happened, or what was wrong and what to do."""

    success: bool
    message: str


@dataclass(frozen=True)
class Overlay:
    """What the debug image shows: ``rgb`` ``(H, W, 3) uint8`` and the tracked ``points`` ``(n, 2)`` px,
    ``visible`` ``(n,) bool``."""

    rgb: np.ndarray
    points: np.ndarray
    visible: np.ndarray

    def render(self) -> np.ndarray:
        """``(H, W, 3) uint8``: the frame with visible points green and hidden ones orange."""
        import cv2

        img = self.rgb.copy()
        for (u, v), vis in zip(self.points, self.visible):
            cv2.circle(img, (int(round(u)), int(round(v))), 2, (0, 255, 0) if vis else (255, 160, 0), -1)
        return img


@dataclass(frozen=True)
class Scored:
    """One frame's reward (metres for 3-D points, pixels for 2-D), as handed to the sink."""

    reward: float
    stamp_ns: int
    latency_ms: float  # from the colour image's receipt to now
    overlay: Overlay | None = None  # with publish_debug_image


@dataclass(frozen=True)
class Problem:
    """Something wrong with the input, and when (``at_ns``, clock time) it was last seen."""

    text: str
    at_ns: int

    def aged(self, now_ns: int) -> str:
        return f'{self.text} ({(now_ns - self.at_ns) / 1e9:.1f} s ago)'


@dataclass(frozen=True)
class Diagnostics:
    """A status for /diagnostics: ``level`` 'ok', 'warn' or 'error', a message and ``values``."""

    level: str
    message: str
    values: dict[str, str]


class Sink(Protocol):
    """Where the pipeline's outputs go (the node implements it with publishers and its logger)."""

    def reward(self, scored: Scored) -> None: ...

    def episode_return(self, value: float) -> None: ...

    def log(self, level: str, text: str) -> None: ...


@dataclass
class Counters:
    """Frames counted since the pipeline started."""

    frames_in: int = 0  # colour messages received
    frames_paired: int = 0  # colour images that left the pairer with what they need
    frames_processed: int = 0  # rewards handed out
    episodes: int = 0  # episodes started
    demo_loads: int = 0  # demo loads started
    camera_pauses: int = 0  # in running episodes: colour frames came again after more than max_frame_age_s
    dropped: Counter[str] = field(default_factory=Counter)  # by cause, DROPPED
    rejected: Counter[str] = field(default_factory=Counter)  # by cause, REJECTED

    def values(self) -> dict[str, int]:
        out = {'frames_in': self.frames_in, 'frames_paired': self.frames_paired,
               'frames_processed': self.frames_processed, 'frames_dropped': sum(self.dropped.values()),
               'frames_rejected': sum(self.rejected.values()), 'episodes': self.episodes, 'demo_loads': self.demo_loads,
               'camera_pauses': self.camera_pauses}
        out.update({f'frames_dropped_{c}': self.dropped[c] for c in DROPPED})
        out.update({f'frames_rejected_{c}': self.rejected[c] for c in REJECTED})
        return out


@dataclass
class _Episode:
    """The running (or armed) episode's bookkeeping."""

    armed_ns: int
    first_stamp_ns: int = -1  # -1 while armed
    last_stamp_ns: int = -1  # of the last frame scored
    rejected: int = 0
    last_error: str = ''
    dropped_at_start: Counter[str] = field(default_factory=Counter)
    pauses: int = 0  # gaps of more than max_frame_age_s between colour frames
    longest_pause_s: float = 0.0


def _stamp_of(msg: Any, topic: str) -> int:
    """The header stamp (ns) of a parsed image (``stamp_ns``) or of a message with a ``header``."""
    if hasattr(msg, 'stamp_ns'):
        return int(msg.stamp_ns)
    header = getattr(msg, 'header', None)
    if header is None:
        msg_ = f'a message on {topic} has no header stamp; pass stamp_ns with an array'
        raise InputError(msg_)
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _frame_id_of(msg: Any) -> str:
    """The ``header.frame_id`` of a parsed image (``frame_id``) or of a message with a ``header``; '' for an
    array or where there is none."""
    if hasattr(msg, 'frame_id'):
        return str(msg.frame_id).lstrip('/')
    header = getattr(msg, 'header', None)
    return str(getattr(header, 'frame_id', '') or '').lstrip('/')


def _summary(counts: Mapping[str, int]) -> str:
    return ', '.join(f'{n} {cause.replace("_", " ")}' for cause, n in counts.items() if n)


#: Parameters that name a weights file: a new value must be a file when it is set (not when an episode first
#: needs it).
WEIGHT_FILE_PARAMETERS = ('descriptors_weights', 'ptrack_weights', 'cotracker_checkpoint', 'dinov2_checkpoint')


class LivePipeline:
    """Pairing, queue, worker, demo and episode of the live reward, driven by plain calls.

    Args:
        values: parameter values by name (:data:`p2r_ros.config.ALL_SPECS`; the rest keep their defaults).
            A bad value raises :class:`ConfigError`, and so does a ``demo_path`` that cannot be a demo.
        topics: the camera topics as resolved (remapped), for messages.
        sink: where rewards, returns and log lines go.
        clock: monotonic time in ns (receipt times, ages, timeouts).
        threaded: score frames on a worker thread; without it, :meth:`process_queued` scores them
            (and :meth:`end_episode` does).
        scorer_factory: builds the :class:`EpisodeScorer` of a loaded demo (a bench passes another tracker).
    """

    def __init__(self, values: Mapping[str, Any] | None = None, *, topics: CameraTopics = CameraTopics(), sink: Sink,
                 clock: Callable[[], int] = time.monotonic_ns, threaded: bool = True,
                 scorer_factory: Callable[[DemoTracks, Any], EpisodeScorer] = EpisodeScorer) -> None:
        self.values = {name: spec.default for name, spec in ALL_SPECS.items()}
        self.values.update({k: ALL_SPECS[k].validate(v) for k, v in (values or {}).items() if k in ALL_SPECS})
        self._scorer_cfg = scorer_config({k: self.values[k] for k in SCORER_SPECS})
        self._node_cfg = node_config({k: self.values[k] for k in NODE_SPECS})
        if self._node_cfg.demo_path:
            check_demo_source(self._node_cfg.demo_path, self._demo_topics())
        self.sink, self.clock = sink, clock
        #: The topics as the node resolved them (remapped), and those read: a ``camera`` preset's, or these.
        self.given_topics = topics
        self.topics = preset_topics(self._node_cfg.camera, topics)
        self._scorer_factory = scorer_factory
        self.counters = Counters()
        self._lock = threading.RLock()
        self._scorer: EpisodeScorer | None = None
        self._demo_status, self._demo_error = 'none', ''
        self._generation = 0
        self._pending: set[str] = set()  # changed names that wait for the episode to end
        self._episode: _Episode | None = None
        self._latest: PairedFrame | None = None  # the newest paired frame since the last episode ended
        self._last_colour_ns: int | None = None  # when the last colour image came (clock)
        self._pause_told = False  # the running pause of the colour stream was logged
        self._colour_since_end = 0
        self._ended_once = False
        self._ended_ns = -1  # when the last episode ended (clock), -1 before the first
        self._problem: Problem | None = None
        self._camera_pose: np.ndarray | None = None  # (4, 4) of the colour camera in the world, or None
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._last_diag_ns: int | None = None
        self._warned: dict[str, tuple[int, int]] = {}  # kind -> (when last logged, how many held back since)
        self._warn_lock = threading.Lock()
        self._pairer = self._make_pairer()
        self._queue: deque[tuple[_Episode, PairedFrame]] = deque()  # each frame with the episode it came in
        self._cv = threading.Condition()
        self._busy = self._stop = False
        self._worker = threading.Thread(target=self._work, name='p2r_worker', daemon=True) if threaded else None
        if self._worker is not None:
            self._worker.start()
        self._reload()

    # -- parameters ------------------------------------------------------------------------------
    def check(self, changes: Mapping[str, Any]) -> str:
        """Why ``changes`` (name -> value) cannot be applied, or '' when they can. Names that are not
        p2r_ros parameters are left alone; setting a parameter to its value is always fine."""
        new = dict(self.values)
        try:
            for name, value in changes.items():
                if name in ALL_SPECS:
                    new[name] = ALL_SPECS[name].validate(value)
            scorer_config({k: new[k] for k in SCORER_SPECS})
            node_config({k: new[k] for k in NODE_SPECS})
            for name in WEIGHT_FILE_PARAMETERS:
                path = new.get(name)
                if path and path != self.values.get(name) and not Path(path).is_file():
                    return (f'{name}: {path} is not a file; give a weights file (the one it names stays in use), or '
                            '"" for the shipped one')
            if new['demo_path'] != self.values['demo_path'] or any(
                    new[k] != self.values[k] for k in NODE_SPECS if k.startswith('demo_')):
                if not new['demo_path']:
                    return 'demo_path cannot be emptied; set it to a prepared .npz, a bag or a video'
                check_demo_source(new['demo_path'], self._demo_topics(new))
        except P2RError as err:
            return str(err)
        return ''

    def apply(self, changes: Mapping[str, Any]) -> list[str]:
        """Apply changes that :meth:`check` accepted; returns what to log about when they take effect.

        Changes that take effect at the next episode are gathered and applied together (one demo reload)
        at the next :meth:`tick` between episodes, or when the running episode ends.
        """
        valid = {k: ALL_SPECS[k].validate(v) for k, v in changes.items() if k in ALL_SPECS}
        changed = {k: v for k, v in valid.items() if v != self.values[k]}
        if not changed:
            return []
        with self._lock:
            self.values.update(changed)
            now = [k for k in changed if ALL_SPECS[k].applies != NEXT_EPISODE]
            if now:
                self._node_cfg = dataclasses.replace(self._node_cfg, **{k: changed[k] for k in now})
                self._pairer.tolerance_ns = int(self._node_cfg.sync_tolerance_s * 1e9)
                self._pairer.timeout_ns = int(self._node_cfg.sync_timeout_s * 1e9)
                self.topics = preset_topics(self._node_cfg.camera, self.given_topics)
            later = sorted(set(changed) - set(now))
            self._pending.update(later)
            running = self._episode is not None
        if not later:
            return []
        when = 'when the running episode ends' if running else 'before the next episode'
        return [f'{", ".join(later)} changed; applied {when}']

    @property
    def companions(self) -> tuple[str, ...]:
        """The streams colour is paired with now: 'depth' and/or 'mask' (subscribe to these only)."""
        return self._pairer.needs

    # -- messages (called as they arrive; short) ------------------------------------------------
    def subscribed(self, role: str) -> str:
        """The topic that a stream is read from: its topic, or image_transport's compressed subtopic of it as
        ``color_transport`` / ``depth_transport`` say."""
        topic = self.topics.of(role)
        transport = {'color': self._node_cfg.color_transport, 'depth': self._node_cfg.depth_transport}.get(role, 'raw')
        return topic if transport == 'raw' else compressed_topic(topic, role)

    def push(self, role: str, payload: Any, stamp_ns: int | None = None) -> None:
        """A message of ``role`` ('color', 'depth' or 'mask'): serialized ``sensor_msgs/Image`` CDR bytes
        (read in place), an Image-like object, or an array (rgb ``(H, W, 3) uint8``, depth ``(H, W)
        float32`` m, mask ``(H, W) bool``) with its ``stamp_ns``."""
        self._push(role, payload, stamp_ns, compressed=False)

    def push_compressed(self, role: str, payload: Any) -> None:
        """A ``sensor_msgs/CompressedImage`` of ``role`` ('color': jpeg/png; 'depth': compressedDepth), serialized
        (CDR bytes) or as a message object. It is decoded on the worker thread, not here."""
        self._push(role, payload, None, compressed=True)

    def _push(self, role: str, payload: Any, stamp_ns: int | None, *, compressed: bool) -> None:
        now = self.clock()
        topic = self.subscribed(role) if compressed else self.topics.of(role)
        if role == 'color':
            self.counters.frames_in += 1
            self._colour_since_end += 1
            self._colour_came(now)
        try:
            if compressed:
                payload = images.compressed_from_cdr(payload, topic) if isinstance(
                    payload, (bytes, bytearray, memoryview)) else images.compressed_message(payload, topic)
            elif isinstance(payload, (bytes, bytearray, memoryview)):
                payload = images.image_from_cdr(payload, topic)
            if stamp_ns is None:
                stamp_ns = _stamp_of(payload, topic)
        except P2RError as err:
            self._reject('message', f'message dropped: {err}')
            return
        h, w = payload.shape[:2] if isinstance(payload, np.ndarray) else (int(payload.height), int(payload.width))
        if too_big := self._too_big(h, w, topic):
            self._reject('size', too_big)
            return
        if role == 'color' or role in self._pairer.needs:
            self._take(self._pairer.add(role, stamp_ns, payload, now))

    def _too_big(self, h: int, w: int, topic: str) -> str:
        """Why an image of ``h`` x ``w`` px on ``topic`` is refused (more than ``max_image_pixels``), or ''."""
        limit = self._node_cfg.max_image_pixels
        if h * w <= limit:
            return ''
        return (f'an image of {w}x{h} px ({h * w / 1e6:.1f} megapixels) on {topic} is refused: more than '
                f'max_image_pixels = {limit}; give the camera a lower resolution, or raise max_image_pixels')

    def camera_info(self, msg: Any) -> None:
        """A ``sensor_msgs/CameraInfo``-like message (``k``), or a ``(3, 3)`` K in pixels."""
        try:
            model = images.CameraModel(images.checked_K(msg, self.topics.camera_info)) if isinstance(msg, np.ndarray) \
                else images.camera_model(msg, self.topics.camera_info)
        except P2RError as err:
            self._reject('camera_info', f'camera_info received but unusable: {err}')
            return
        self._take(self._pairer.add('info', 0, model, self.clock()))

    def camera_pose(self, msg: Any) -> None:
        """The colour camera's pose: a ``geometry_msgs/TransformStamped``-like message (the camera's optical frame,
        ``child_frame_id``, in the world, ``header.frame_id``), or a ``(4, 4)`` array. Frames from now on carry it;
        with a demo of known camera pose, an episode then sees the demo from this camera (``view_warp``)."""
        try:
            T = check_pose(msg, 'the camera pose') if isinstance(msg, np.ndarray) else transform_matrix(msg.transform)
        except P2RError as err:
            self._reject('camera_pose', f'camera pose received but unusable: {err}; the last usable pose stays in use')
            return
        frames = '' if isinstance(msg, np.ndarray) else f' ({msg.child_frame_id} in {msg.header.frame_id})'
        if self._camera_pose is None or not np.array_equal(T, self._camera_pose):
            self.sink.log('info', f'camera pose received{frames}: at {np.round(T[:3, 3], 4).tolist()} m')
        with self._lock:
            self._camera_pose = T
            if self._pairer_needs()[1] != self._pairer.need_info:
                self._pairer = self._make_pairer()  # from now on colour waits for camera_info

    def _take(self, frames: list[PairedFrame]) -> None:
        """Paired frames: the newest is remembered (a start may take it), and in an episode they are queued.

        Not under the pipeline's lock, which the worker holds while it scores: receiving never waits for scoring.
        Each frame is queued with its episode: one queued as an episode ends is dropped by the end, or ignored
        by the worker (it never reaches the next episode).
        """
        if not frames:
            return
        self.counters.frames_paired += len(frames)
        self._latest = frames[-1]
        ep = self._episode
        if ep is None:
            return
        full = 0
        with self._cv:
            for f in frames:
                if len(self._queue) >= self._node_cfg.frame_queue_size:
                    self._queue.popleft()
                    self.counters.dropped['queue_full'] += 1
                    full += 1
                self._queue.append((ep, f))
            self._cv.notify()
        if full:
            self._problem_now('queue_full', f'frames are dropped: the worker falls behind the camera (frame_queue_size '
                                            f'= {self._node_cfg.frame_queue_size}; '
                                            f'{self.counters.dropped["queue_full"]} so far)')

    def _colour_came(self, now: int) -> None:
        """Count a pause of the colour stream in a running episode (a camera stopped, a publisher restarted)."""
        last, self._last_colour_ns, self._pause_told = self._last_colour_ns, now, False
        ep = self._episode
        if last is None or ep is None or ep.first_stamp_ns < 0:
            return
        gap = (now - last) / 1e9
        if gap > self._node_cfg.max_frame_age_s:
            ep.pauses += 1
            ep.longest_pause_s = max(ep.longest_pause_s, gap)
            self.counters.camera_pauses += 1
            self.sink.log('info', f'frames on {self.topics.color} came again after {gap:.1f} s without any; the '
                                  'running episode goes on')

    def _dropped(self, cause: str, stamp_ns: int) -> None:
        """The pairer gave up a colour image (it is counted already): say why, naming the topics."""
        t, ncfg = self.topics, self._node_cfg
        why = {'unpaired_depth': (f'no depth on {t.depth} within sync_tolerance_s = {ncfg.sync_tolerance_s:g} s of '
                                  f'their stamps', f'check that {t.depth} is published, or ' + (
                                      'set use_depth: false to score 2-D points on colour alone'
                                      if self._scorer_cfg.point_dims == '2d' else 'set point_dims 2d')),
               'unpaired_mask': (f'no agent mask on {t.agent_mask} within sync_tolerance_s = '
                                 f'{ncfg.sync_tolerance_s:g} s of their stamps',
                                 f'check that {t.agent_mask} is published, or set agent_occlusion false'),
               'no_camera_info': (f'no usable camera_info on {t.camera_info}' +
                                  (' (the last one received was unusable)' if self.counters.rejected['camera_info']
                                   else ''), f'check that {t.camera_info} is published with a calibrated K'),
               'pairing_backlog': ('too many colour images wait for their companions',
                                   f'check the stamps of {", ".join(t.of(r) for r in self._pairer.needs)}')}
        what, todo = why.get(cause, (cause.replace('_', ' '), ''))
        self._problem_now(cause, f'colour frames on {t.color} are dropped: {what} '
                                 f'({self.counters.dropped[cause]} so far); {todo}')

    def _reject(self, cause: str, text: str) -> None:
        self.counters.rejected[cause] += 1
        self._problem_now(cause, text)

    def _problem_now(self, kind: str, text: str) -> None:
        """The last problem is ``text``; it is logged as a warning, at most once per :data:`WARN_PERIOD_S` per kind."""
        now = self.clock()
        self._problem = Problem(text, now)
        with self._warn_lock:
            last, held = self._warned.get(kind, (None, 0))
            if last is not None and (now - last) / 1e9 < WARN_PERIOD_S:
                self._warned[kind] = (last, held + 1)
                return
            self._warned[kind] = (now, 0)
        self.sink.log('warn', text + (f' (and {held} more like it in the last {(now - last) / 1e9:.1f} s)' if held else ''))

    # -- services --------------------------------------------------------------------------------
    def start_episode(self) -> Answer:
        """Start on the newest frame when it is fresh, else arm: the episode starts on the next frame."""
        with self._lock:
            if self._pending and self._episode is None:
                self._apply_pending()
            problem = self._demo_problem()
            if problem:
                return Answer(False, problem)
            if self._episode is not None:
                what = 'running' if self._episode.first_stamp_ns >= 0 else 'armed (it starts on the next frame)'
                return Answer(False, f'an episode is already {what}; call ~/end_episode first')
            now = self.clock()
            latest = self._latest
            if latest is not None and (now - latest.received_ns) / 1e9 <= self._node_cfg.max_frame_age_s:
                try:
                    return Answer(True, self._start_on(latest))
                except P2RError as err:
                    return Answer(False, f'cannot start the episode: {err}')
            self._episode = _Episode(armed_ns=now, dropped_at_start=Counter(self.counters.dropped))
            return Answer(True, f'episode armed: {self._why_no_frame(now)}; it starts on the next frame, if one '
                                f'comes within start_timeout_s = {self._node_cfg.start_timeout_s:g} s')

    def end_episode(self) -> Answer:
        """End the episode once the frames already queued are scored; the return goes to the sink too."""
        with self._lock:
            ep = self._episode
            if ep is None:
                return Answer(False, 'no episode is running; call ~/start_episode first')
        self._drain(END_DRAIN_S)  # an armed episode, too, may have a frame queued that starts it
        with self._lock:
            if self._episode is not ep:  # ended meanwhile by another caller
                return Answer(False, 'no episode is running; call ~/start_episode first')
            if ep.first_stamp_ns < 0:
                why = self._why_no_frame(self.clock())  # before _end, which forgets the newest frame
                self._end(cancelled=True)
                return Answer(False, 'no episode was running: the armed one was cancelled before a frame started '
                                     f'it ({why})')
            record = self._scorer.end()
            dropped = Counter(self.counters.dropped)
            dropped.subtract(ep.dropped_at_start)
            self._end(cancelled=False)
        self.sink.episode_return(float(record.episode_return))
        message = f'episode return {record.episode_return:.6f} over {record.frames} frames'
        if record.limit_note:
            message += f'; {record.limit_note}'
        if ep.rejected:
            message += f'; {ep.rejected} frame(s) were rejected (last: {ep.last_error})'
        if sum(dropped.values()):
            message += f'; {sum(dropped.values())} frame(s) were dropped ({_summary(dropped)})'
        if ep.pauses:
            message += (f'; the camera paused {ep.pauses} time(s) (no frame for more than max_frame_age_s = '
                        f'{self._node_cfg.max_frame_age_s:g} s; the longest {ep.longest_pause_s:.1f} s)')
        return Answer(True, message)

    # -- periodic --------------------------------------------------------------------------------
    def tick(self) -> Diagnostics | None:
        """Call it often (every 50 ms): pairing timeouts, an armed start's timeout, changes waiting for a
        pause between episodes. Returns diagnostics every ``diagnostics_period_s``, else None."""
        now = self.clock()
        self._take(self._pairer.poll(now))
        with self._lock:
            ep = self._episode
            if ep is not None and ep.first_stamp_ns < 0 and (now - ep.armed_ns) / 1e9 > self._node_cfg.start_timeout_s:
                why = self._why_no_frame(now)
                self._end(cancelled=True)
                self.sink.log('error', f'the armed episode was cancelled: no frame started it within start_timeout_s = '
                                       f'{self._node_cfg.start_timeout_s:g} s ({why})')
            if self._pending and self._episode is None:
                self._apply_pending()
            last = self._last_colour_ns
            if ep is not None and ep.first_stamp_ns >= 0 and last is not None and not self._pause_told and \
                    (now - last) / 1e9 > self._node_cfg.max_frame_age_s:
                self._pause_told = True
                self._problem_now('camera_pause', f'no frame on {self.topics.color} for {(now - last) / 1e9:.1f} s '
                                                  'in the running episode; it goes on when frames come again')
        if self._last_diag_ns is not None and (now - self._last_diag_ns) / 1e9 < self._node_cfg.diagnostics_period_s:
            return None
        self._last_diag_ns = now
        return self.diagnostics()

    def diagnostics(self) -> Diagnostics:
        now = self.clock()
        with self._lock:
            ep, scorer, status = self._episode, self._scorer, self._demo_status
            running = ep is not None and ep.first_stamp_ns >= 0
            live = int(scorer.visible.sum()) if running and scorer is not None else 0
            frames, note, changed = (scorer.frames, scorer.limit_note, scorer.rewards_limited) \
                if running and scorer is not None else (0, '', False)
            lat = np.array(self._latencies) if self._latencies else np.zeros(1)  # the worker appends under the lock
        values: dict[str, Any] = {**self.counters.values(), 'live_points': live, 'episode_active': running,
                                  'episode_frames': frames, 'episode_limit': note,
                                  'seconds_since_frame': '' if self._last_colour_ns is None else
                                  f'{(now - self._last_colour_ns) / 1e9:.1f}',
                                  'episode_armed': ep is not None and not running, 'demo_status': status,
                                  'demo_path': self._node_cfg.demo_path,
                                  'latency_ms_p50': float(np.percentile(lat, 50)),
                                  'latency_ms_p99': float(np.percentile(lat, 99)),
                                  'last_problem': self._problem.aged(now) if self._problem else '',
                                  'subscribed': ' '.join(self.subscribed(r) for r in ('color', *self._pairer.needs)),
                                  'transport_hint': self._transport_hint() if not self.counters.frames_in else ''}
        if status in ('failed', 'none'):
            level, message = 'error', self._demo_problem()
        elif status == 'ready' and self._demo_error:
            level, message = 'warn', f'a new demo failed to load, the previous one stays in use: {self._demo_error}'
        elif status == 'loading':
            level, message = 'warn', 'demo loading'
        else:
            level, message = 'ok', 'episode running' if running else ('episode armed' if ep else 'idle')
            if changed:
                level, message = 'warn', f'episode running; {note}'
        return Diagnostics(level, message, {k: str(v) for k, v in values.items()})

    # -- state, for callers and tests ------------------------------------------------------------
    @property
    def demo_status(self) -> str:
        """'none' (no demo_path), 'loading', 'ready' or 'failed'."""
        return self._demo_status

    @property
    def demo_error(self) -> str:
        return self._demo_error

    @property
    def episode_state(self) -> str:
        """'idle', 'armed' or 'running'."""
        ep = self._episode
        return 'idle' if ep is None else ('running' if ep.first_stamp_ns >= 0 else 'armed')

    def wait_for_demo(self, timeout_s: float = 30.0) -> bool:
        """Wait until no demo is loading (ticking meanwhile); True when one is ready."""
        deadline = time.monotonic() + timeout_s
        while (self._demo_status == 'loading' or self._pending) and time.monotonic() < deadline:
            self.tick()
            time.sleep(0.01)
        return self._demo_status == 'ready'

    def process_queued(self) -> int:
        """Score the queued frames in this thread (without a worker thread); returns how many."""
        n = 0
        while self._pop_and_process():
            n += 1
        return n

    def close(self) -> None:
        """Stop the worker thread."""
        with self._lock:
            self._generation += 1  # a demo still loading is not used
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=2.0)

    # -- demo ------------------------------------------------------------------------------------
    def _demo_topics(self, values: Mapping[str, Any] | None = None) -> CameraTopics:
        v = values or self.values
        return CameraTopics(color=v['demo_color_topic'], depth=v['demo_depth_topic'],
                         camera_info=v['demo_camera_info_topic'], agent_mask=v['demo_agent_mask_topic'])

    def _demo_problem(self) -> str:
        if self._demo_status == 'none':
            return 'no demo: demo_path is empty; set it to a prepared .npz, a bag or a video'
        if self._demo_status == 'loading':
            return f'the demo is loading ({self._node_cfg.demo_path}); try again in a moment'
        if self._demo_status == 'failed':
            return f'the demo failed to load: {self._demo_error}'
        return ''

    def _apply_pending(self) -> None:
        """Changes that waited for a pause between episodes (lock held)."""
        names, self._pending = self._pending, set()
        self._scorer_cfg = scorer_config({k: self.values[k] for k in SCORER_SPECS})
        self._node_cfg = node_config({k: self.values[k] for k in NODE_SPECS})
        needs = self._pairer_needs()
        if needs != (self._pairer.needs, self._pairer.need_info):
            self._pairer = self._make_pairer()
        if any(n in SCORER_SPECS or n.startswith('demo_') for n in names):
            self._reload()

    def _reload(self) -> None:
        """Load the demo in the background; the one in use stays until this one is ready."""
        with self._lock:
            self._generation += 1
            gen, cfg, path, topics = self._generation, self._scorer_cfg, self._node_cfg.demo_path, self._demo_topics()
            tolerance = self._node_cfg.sync_tolerance_s
            if not path:
                self._demo_status, self._scorer = 'none', None
                return
            self._demo_status, self._demo_error = 'loading', ''
            self.counters.demo_loads += 1
        threading.Thread(target=self._load, args=(gen, cfg, path, topics, tolerance), name='p2r_demo_loader',
                         daemon=True).start()

    def _load(self, gen: int, cfg: Any, path: str, topics: CameraTopics, tolerance_s: float) -> None:
        t0 = time.monotonic()
        try:
            demo = load_demo(Path(path), cfg, topics, tolerance_s=tolerance_s)
            scorer = self._scorer_factory(demo, cfg)
            # The first episode start then matches at its usual speed (on another camera too, where asked).
            scorer.warm_up(cross_view=bool(self.values['preload_cross_view_matcher']))
        except Exception as err:  # P2RError: the demo's fault; anything else a bug, but never a stuck 'loading'
            why = str(err) if isinstance(err, P2RError) else f'unexpected error ({type(err).__name__}: {err})'
            with self._lock:
                if gen != self._generation:
                    return
                kept = self._scorer is not None
                self._demo_status, self._demo_error = ('ready', why) if kept else ('failed', why)
                self._problem = Problem(f'demo {path} failed to load: {why}', self.clock())
            self.sink.log('error', f'demo {path} failed to load: {why}' +
                          ('; the demo loaded before stays in use' if kept else ''))
            return
        with self._lock:
            if gen != self._generation:
                return
            self._scorer, self._demo_status, self._demo_error = scorer, 'ready', ''
            if self._pairer_needs() != (self._pairer.needs, self._pairer.need_info):
                self._pairer = self._make_pairer()  # this demo's objects are found again in the depth
        self.sink.log('info', f'demo {path} ready: {demo.num_points} points, {demo.length} frames, '
                              f'{demo.metadata.get("dims", 2)}-D{", camera pose known" if demo.camera_pose is not None else ""}, '
                              f'in {time.monotonic() - t0:.2f} s')
        if scorer.cross_view_note:
            self.sink.log('warn', scorer.cross_view_note)

    # -- pairing ---------------------------------------------------------------------------------
    def _pairer_needs(self) -> tuple[tuple[str, ...], bool]:
        cfg, ncfg = self._scorer_cfg, self._node_cfg
        # 3-D points need depth, and so do a demo's objects (in 2-D too): the object tracker fits each to the depth,
        # and the start finds each again in it (object_placement), as offline.
        objects = self._scorer is not None and self._scorer.objects_read_depth
        depth = ncfg.use_depth and (cfg.point_dims != '2d' or objects)
        mask = cfg.tracker == 'lk' and cfg.agent_occlusion  # the one user of a rollout mask
        # A camera of known pose needs its K to see the demo from there, in 2-D too: frames wait for camera_info.
        info = depth or (self._camera_pose is not None and cfg.view_warp != 'off')
        return tuple(r for r, on in (('depth', depth), ('mask', mask)) if on), info

    def _make_pairer(self) -> StampPairer:
        needs, info = self._pairer_needs()
        ncfg = self._node_cfg
        pairer = StampPairer(depth='depth' in needs, mask='mask' in needs, info=info,
                             tolerance_ns=int(ncfg.sync_tolerance_s * 1e9), timeout_ns=int(ncfg.sync_timeout_s * 1e9),
                             unpaired='drop', on_drop=self._dropped)
        pairer.dropped = self.counters.dropped  # one count of dropped frames, by cause
        return pairer

    def _why_no_frame(self, now: int) -> str:
        """Why no frame can start an episode now (resolved topic names, the last problem and its age)."""
        t = self.topics
        with_what = ''.join(f' (with {t.of(r)})' for r in self._pairer.needs)
        # A problem seen before the last episode ended belongs to that episode, not to this start.
        current = self._problem is not None and self._problem.at_ns >= self._ended_ns
        problem = self._problem.aged(now) if current else ''
        if self._latest is not None:
            age = (now - self._latest.received_ns) / 1e9
            why = (f'the newest frame on {t.color}{with_what} arrived {age:.1f} s ago (more than '
                   f'max_frame_age_s = {self._node_cfg.max_frame_age_s:g} s)')
        elif self._colour_since_end:
            why = f'images arrive on {t.color} but none was paired{with_what}'
            dropped = _summary(self.counters.dropped)
            why += f' (dropped so far: {dropped})' if dropped else ''
            why += self._depth_in_2d_hint(advise='use_depth: false' not in problem)
        elif self._ended_once:
            why = f'no frame on {t.color} since the last episode ended'
        else:
            why = f'no frame received yet on {self.subscribed("color")}{with_what}'
            hint = self._transport_hint()
            why += f'; {hint}' if hint else ''
        if problem:
            why += f'; last problem: {problem}'
        return why

    def _depth_in_2d_hint(self, *, advise: bool = True) -> str:
        """Why 2-D points wait for depth here, and (with ``advise``, where the last problem does not say it) how to
        score a colour camera alone; '' where 2-D does not pair depth, or where no frame lacked it."""
        if self._scorer_cfg.point_dims != '2d' or 'depth' not in self._pairer.needs:
            return ''
        if not (self.counters.dropped['unpaired_depth'] or self.counters.dropped['no_camera_info']):
            return ''
        cfg = self._scorer_cfg
        uses = ' and '.join(name for name, on in (('object_tracker icp', cfg.object_tracker == 'icp'),
                                                   ('object_placement', cfg.object_placement)) if on)
        why = f'; 2-D points pair depth and camera_info here (the demo knows its objects, for {uses})'
        if not advise:
            return why
        return (f'{why}: publish {self.subscribed("depth")} and {self.topics.camera_info}, or set use_depth: false to '
                'score on colour alone')

    def _transport_hint(self) -> str:
        """Where a camera publishes a stream in a type or transport that the node does not read: what to set
        (from the graph's topic types, where the sink can list them); '' where nothing looks wrong."""
        topic_types = getattr(self.sink, 'topic_types', None)
        if topic_types is None:
            return ''
        try:
            known: Mapping[str, Sequence[str]] = topic_types()
        except Exception:  # the graph cannot be listed now: no hint
            return ''
        for role, param, packed in (('color', 'color_transport', 'compressed'),
                                    ('depth', 'depth_transport', 'compressedDepth')):
            if role != 'color' and role not in self._pairer.needs:
                continue
            base, now = self.topics.of(role), self.subscribed(role)
            sub = compressed_topic(base, role)
            if now == base and COMPRESSED_TYPE in known.get(sub, ()):
                return f'a CompressedImage publisher is on {sub}; set {param}: {packed}'
            if now == base and COMPRESSED_TYPE in known.get(base, ()):
                return (f'{base} carries sensor_msgs/msg/CompressedImage, not Image; remap the {role} topic to the one '
                        f'it compresses and set {param}: {packed}')
            if now == sub and not known.get(sub) and IMAGE_TYPE in known.get(base, ()):
                return f'nothing is published on {sub}, but raw images are on {base}; set {param}: raw'
        return ''

    # -- episode ---------------------------------------------------------------------------------
    def _to_frame(self, paired: PairedFrame) -> Frame:
        t = self.topics
        rgb, depth, mask = paired.color, paired.depth, paired.mask
        if depth is not None and not isinstance(depth, np.ndarray):
            images.check_registered(_frame_id_of(depth), _frame_id_of(rgb), self.subscribed('depth'),
                                    self.subscribed('color'))
        if isinstance(rgb, images.RawCompressed):
            rgb = images.compressed_color_to_rgb(rgb, self.subscribed('color'))
            if too_big := self._too_big(*rgb.shape[:2], self.subscribed('color')):  # its header did not say
                raise InputError(too_big)
        elif not isinstance(rgb, np.ndarray):
            rgb = images.color_to_rgb(rgb, t.color)
        if isinstance(depth, images.RawCompressed):
            depth = images.compressed_depth_to_metres(depth, self.subscribed('depth'))
        elif depth is not None and not isinstance(depth, np.ndarray):
            depth = images.depth_to_metres(depth, t.depth)
        if mask is not None and not isinstance(mask, np.ndarray):
            mask = images.mask_to_bool(mask, t.agent_mask)
        if depth is not None:
            images.check_same_size(depth, rgb, 'depth', self.subscribed('depth'), t.color)
        pose = self._camera_pose
        model: images.CameraModel | None = paired.info
        if model is not None and model.distorted and self._scorer_cfg.undistort:
            rgb, depth, mask = model.rectify(rgb), model.rectify(depth, nearest=True), model.rectify(mask, nearest=True)
        # K lifts depth; with a camera pose it also projects the demo into this camera's view (2-D too).
        K = model.K if model is not None and (depth is not None or pose is not None) else None
        return Frame(rgb=rgb, depth=depth, K=K, agent_mask=mask, stamp_ns=paired.stamp_ns, camera_pose=pose,
                     camera_frame=_frame_id_of(paired.color)).validated()

    def _start_on(self, paired: PairedFrame) -> str:
        """Start the episode on ``paired`` (lock held); returns the answer, or raises P2RError."""
        frame = self._to_frame(paired)
        t0 = time.monotonic()
        start = self._scorer.start(frame)
        start_ms = (time.monotonic() - t0) * 1e3
        ep = self._episode or _Episode(armed_ns=self.clock(), dropped_at_start=Counter(self.counters.dropped))
        ep.first_stamp_ns = ep.last_stamp_ns = paired.stamp_ns
        self._episode = ep
        self.counters.episodes += 1
        self._hand_out(start.reward, paired, frame)
        message = (f'episode started on the frame stamped {paired.stamp_ns / 1e9:.3f} s: '
                   f'{int(start.alignment.inliers.sum())}/{len(start.matched_points)} points matched '
                   f'({start.matcher}), '
                   f'{start.dims}-D, {start.alignment.kind}, in {start_ms:.0f} ms')
        for w in start.warnings:
            self.sink.log('warn', w)
            message += f'; warning: {w}'
        return message

    def _end(self, *, cancelled: bool) -> None:
        """Back to idle (lock held): the next episode starts on a frame that arrives after this."""
        if cancelled and self._scorer is not None and self._scorer.active:
            self._scorer.abort()
        self._episode = None
        self._latest = None
        self._colour_since_end = 0
        self._ended_once = True
        self._ended_ns = self.clock()
        with self._cv:
            self._queue.clear()

    def _pop_and_process(self) -> bool:
        """Score the oldest queued frame, if there is one (False when none). The frame is taken off the queue under
        the pipeline's lock, so that an episode's end (which clears the queue under it) and the frame agree."""
        with self._lock:
            with self._cv:
                if not self._queue:
                    return False
                ep, paired = self._queue.popleft()
            if ep is self._episode:  # else it came in an episode that has ended
                self._process(ep, paired)
            return True

    def _process(self, ep: _Episode, paired: PairedFrame) -> None:
        """Score ``paired`` in ``ep``, the episode now (lock held)."""
        if ep.first_stamp_ns < 0:  # armed: this frame starts the episode, or says why not
            try:
                self.sink.log('info', self._start_on(paired))
            except P2RError as err:
                self._reject('frame', f'the armed episode cannot start on the frame stamped '
                                      f'{paired.stamp_ns / 1e9:.3f} s: {err}')
            return
        if paired.stamp_ns <= ep.last_stamp_ns:
            self._reject_in(ep, 'stamp', f'frame stamped {paired.stamp_ns / 1e9:.3f} s rejected: not later than the '
                                         f'last one scored ({ep.last_stamp_ns / 1e9:.3f} s): a stream replayed or '
                                         'sent twice, or was the camera clock reset? End the episode and start another')
            return
        try:
            frame = self._to_frame(paired)
            reward = self._scorer.step(frame)
        except P2RError as err:
            self._reject_in(ep, 'frame', f'frame rejected: {err}', last=str(err))
            return
        ep.last_stamp_ns = paired.stamp_ns
        self._hand_out(reward, paired, frame)
        if self._scorer.frames == self._scorer.config.max_episode_frames + 1:  # once, as it passes the limit
            self.sink.log('warn' if self._scorer.rewards_limited else 'info',
                          f'the episode is longer than max_episode_frames: {self._scorer.limit_note}')

    def _reject_in(self, ep: _Episode, cause: str, text: str, *, last: str = '') -> None:
        """Reject a frame of the running episode: counted in it, ``last`` (or ``text``) named at its end."""
        ep.rejected += 1
        ep.last_error = last or text
        self._reject(cause, text)

    def _hand_out(self, reward: float, paired: PairedFrame, frame: Frame) -> None:
        overlay = None
        if self._node_cfg.publish_debug_image:
            overlay = Overlay(frame.rgb, self._scorer.points_2d.copy(), self._scorer.visible.copy())
        latency_ms = (self.clock() - paired.received_ns) / 1e6
        self.counters.frames_processed += 1
        self._latencies.append(latency_ms)
        self.sink.reward(Scored(float(reward), paired.stamp_ns, latency_ms, overlay))

    # -- worker ----------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait(0.1)
                if self._stop:
                    return
                self._busy = True
            try:
                self._pop_and_process()
            except Exception as err:  # never let the worker die
                self.sink.log('error', f'unexpected error while scoring a frame: {err!r}')
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _drain(self, timeout_s: float) -> None:
        """Wait until the frames already queued are scored, so that an episode keeps all its frames."""
        if self._worker is None:
            self.process_queued()
            return
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while (self._queue or self._busy) and time.monotonic() < deadline:
                self._cv.wait(0.02)


__all__ = ['Answer', 'Counters', 'Diagnostics', 'LivePipeline', 'Overlay', 'Problem', 'Scored',
           'Sink']
