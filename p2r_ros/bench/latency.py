"""Live latency and sustained rate of the node for 640x480 RGB-D, beside a bare rclpy subscriber.

The bench process publishes colour (rgb8), depth (32FC1) and camera_info stamped with the wall
clock, and receives the rewards. Two subjects run as their own processes, one after the other:
``reward_node`` (in an episode) and a bare subscriber that publishes a Float32 once it has the
colour and the depth image of a stamp (the floor of an rclpy node that pairs RGB-D on this machine). Latency is receipt of the i-th reward
minus the stamp of the i-th image; a rate is sustained when every frame got its reward.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.errors import P2RError

RATES = (30, 60, 90, 120, 160, 200)


def echo_main() -> None:
    """The baseline: a bare rclpy subscriber to the same images, one Float32 out per colour+depth pair."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float32

    rclpy.init()
    node = rclpy.create_node('p2r_echo')
    pub = node.create_publisher(Float32, '/p2r_echo/reward', QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    colour_stamps: set = set()

    def stamp(m) -> tuple:
        return (m.header.stamp.sec, m.header.stamp.nanosec)

    def on_depth(m) -> None:  # answer once colour and depth of one stamp are both in, as the node must
        if stamp(m) in colour_stamps:
            colour_stamps.discard(stamp(m))
            pub.publish(Float32(data=0.0))

    node.create_subscription(Image, 'color/image_raw', lambda m: colour_stamps.add(stamp(m)), qos_profile_sensor_data)
    node.create_subscription(Image, 'depth/image_raw', on_depth, qos_profile_sensor_data)
    spin_until_stopped(node)


def spin_until_stopped(node: Any) -> None:
    """Spin a bench's child node until SIGINT (or a shutdown), then end it and rclpy."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def ensure_frames(cache: Path) -> tuple[Path, Path]:
    """A 640x480 demo and rollout of drawer-open (recorded once into ``cache``, each in its own process)."""
    from p2r_ros.sim.dataset import build_dataset
    from p2r_ros.sim.recorder import EpisodeSpec

    bags = [cache / f'latency_{name}_640x480' for name in ('demo', 'rollout')]
    specs = [EpisodeSpec(task='drawer-open-v3', out=str(bag), seed=seed, mode='expert', width=640, height=480,
                         stride=4, max_steps=120, depth_encoding='32FC1') for bag, seed in zip(bags, (1, 2))]
    results = build_dataset(specs, cache, workers=1, log=lambda line: None)
    errors = [r['error'] for r in results if 'error' in r]
    if errors:
        msg = f'recording the latency bench\'s episodes failed: {errors[0]}'
        raise P2RError(msg)
    return bags[0], bags[1]


class Bench:
    """Publisher and receiver in this process."""

    def __init__(self, frames: list[Any], *, compressed: bool = False) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image
        from std_msgs.msg import Float32

        from p2r_ros.io.images import compressed_depth_message, image_fields
        from p2r_ros.io.transcode import jpeg_message

        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        # Not the bench's own command line: rcl would read its --node-param NAME:=VALUE as remapping rules.
        rclpy.init(context=self.ctx, args=sys.argv[:1])
        self.node = rclpy.create_node('p2r_latency_bench', context=self.ctx)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_rgb = self.node.create_publisher(Image, '/camera/color/image_raw', qos)
        self.pub_depth = self.node.create_publisher(Image, '/camera/depth/image_raw', qos)
        self.pub_info = self.node.create_publisher(CameraInfo, '/camera/color/camera_info', qos)
        #: Compressed: jpeg colour on .../compressed and compressedDepth 16UC1 on .../compressedDepth (a RealSense
        #: driver's image_transport topics) instead of the raw Images.
        self.compressed = compressed
        self.pub_packed = (self.node.create_publisher(CompressedImage, '/camera/color/image_raw/compressed', qos),
                           self.node.create_publisher(CompressedImage, '/camera/depth/image_raw/compressedDepth', qos)) \
            if compressed else ()
        self.msgs = []
        for f in frames:
            pair = []
            if compressed:
                for fmt, data in (jpeg_message(f.rgb, 90), compressed_depth_message(f.depth, '16UC1')):
                    pair.append(CompressedImage(format=fmt, data=data))
                    pair[-1].header.frame_id = f.camera_frame
            else:
                for arr, enc in ((f.rgb, 'rgb8'), (f.depth, '32FC1')):
                    fl = image_fields(arr, enc)
                    pair.append(Image(height=fl['height'], width=fl['width'], encoding=enc, is_bigendian=0,
                                      step=fl['step'], data=fl['data']))
                    pair[-1].header.frame_id = f.camera_frame  # the bag's camera (the demo's): the same view
            info = CameraInfo(height=f.rgb.shape[0], width=f.rgb.shape[1], k=[float(x) for x in f.K.ravel()])
            self.msgs.append((pair[0], pair[1], info))
        self.received: list[int] = []  # receipt times (ns) of the rewards
        self.values: list[float] = []  # and their values
        self.lock = threading.Lock()
        for topic in ('/p2r_reward/reward', '/p2r_echo/reward'):
            self.node.create_subscription(Float32, topic, self._on_reward, QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._spin = threading.Thread(target=self._spinner, daemon=True)
        self._stop = False
        self._spin.start()

    def _spinner(self) -> None:
        while not self._stop:
            self.ex.spin_once(timeout_sec=0.01)

    def _on_reward(self, msg: Any) -> None:
        with self.lock:
            self.received.append(time.time_ns())
            self.values.append(float(msg.data))

    def publish(self, i: int) -> int:
        rgb, depth, info = self.msgs[i % len(self.msgs)]
        ns = time.time_ns()
        for m in (info, rgb, depth):
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        self.pub_info.publish(info)
        pub_rgb, pub_depth = self.pub_packed if self.compressed else (self.pub_rgb, self.pub_depth)
        pub_rgb.publish(rgb)
        pub_depth.publish(depth)
        return ns

    def clear(self) -> None:
        with self.lock:
            self.received.clear()
            self.values.clear()

    def run(self, rate: float, n: int, *, clear: bool = True) -> tuple[list[int], list[int]]:
        if clear:
            self.clear()
        stamps = []
        t0 = time.perf_counter()
        for i in range(n):
            due = t0 + i / rate
            while time.perf_counter() < due:
                time.sleep(min(0.002, max(0.0, due - time.perf_counter())))
            stamps.append(self.publish(i))
        time.sleep(1.0)
        with self.lock:
            got = list(self.received)
        return stamps, got

    def call(self, service: str) -> Any:
        from std_srvs.srv import Trigger

        cli = self.node.create_client(Trigger, service)
        cli.wait_for_service(timeout_sec=20)
        fut = cli.call_async(Trigger.Request())
        deadline = time.monotonic() + 20
        while not fut.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        self.node.destroy_client(cli)
        return fut.result()

    def wait_subscribers(self, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while self.pub_rgb.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)

    def close(self) -> None:
        self._stop = True
        self._spin.join(timeout=2)
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


def start_on_fresh_frame(bench: Bench, timeout_s: float = 20.0) -> Any:
    """Start the node's episode on a frame just published (not armed for a later one): publish frame 0 and call
    ``~/start_episode`` until it starts there (an armed start is cancelled and tried again). The last answer."""
    deadline = time.monotonic() + timeout_s
    while True:
        bench.publish(0)
        time.sleep(0.2)
        r = bench.call('/p2r_reward/start_episode')
        started = r.success and r.message.startswith('episode started')
        if r.success and not started:
            bench.call('/p2r_reward/end_episode')  # cancel the armed start
        if started or time.monotonic() > deadline:
            return r


def _latency(stamps: list[int], got: list[int]) -> dict[str, float]:
    """p50 and p99 (ms) of the i-th reward's receipt minus the i-th frame's stamp."""
    k = min(len(stamps), len(got))
    lat = (np.array(got[:k]) - np.array(stamps[:k])) / 1e6
    return {'p50_ms': float(np.percentile(lat, 50)), 'p99_ms': float(np.percentile(lat, 99))} if k else {}


#: The bench publishes on /camera/...; the subjects' relative topics are remapped there.
REMAPS = [x for t in ('color/image_raw', 'depth/image_raw', 'color/camera_info') for x in ('-r', f'{t}:=/camera/{t}')]


def node_command(demo_npz: Path, node_params: tuple[str, ...] = ()) -> list[str]:
    """``reward_node`` on the bench's topics, with ``name:=value`` parameters."""
    return [sys.executable, '-m', 'p2r_ros.node', '--ros-args', '-p', f'demo_path:={demo_npz}',
            *[x for p in node_params for x in ('-p', p)], *REMAPS]


def measure(subject: str, bench: Bench, demo_npz: Path, rates: tuple[int, ...], seconds: float,
            node_params: tuple[str, ...] = ()) -> dict[str, Any]:
    if subject == 'node':
        cmd = node_command(demo_npz, node_params)
    else:
        cmd = [sys.executable, '-c', 'from p2r_ros.bench.latency import echo_main; echo_main()', '--ros-args', *REMAPS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out: dict[str, Any] = {'rates': {}}
    try:
        bench.wait_subscribers()
        time.sleep(1.0)
        starts = []
        for rate in rates:
            n = int(rate * seconds)
            if subject == 'node':
                bench.clear()  # the start frame's reward is the first one received
                r = start_on_fresh_frame(bench)
                started = r.success and r.message.startswith('episode started')
                starts.append(float(r.message.split(' in ')[-1].split(' ms')[0]) if started else float('nan'))
            stamps, got = bench.run(rate, n, clear=subject != 'node')
            if subject == 'node':
                bench.call('/p2r_reward/end_episode')
                got = got[1:]  # drop the start frame's reward
            out['rates'][rate] = {'published': n, 'received': len(got), **_latency(stamps, got)}
        sustained = [r for r, v in out['rates'].items() if v['received'] >= v['published']]
        out['max_sustained_hz'] = max(sustained) if sustained else 0
        if starts:
            out['episode_start_ms_median'] = float(np.nanmedian(starts))
    finally:
        out['stop'] = stop_process(proc)
    return out


def stop_process(proc: subprocess.Popen, grace_s: float = 10.0) -> str:
    """End a child the bench started: SIGINT (the node ends its episode), then SIGKILL if it has not exited within
    ``grace_s``. Never raises, so a child that hangs costs no figure already measured; says how it ended."""
    import signal

    if proc.poll() is not None:
        return f'exited by itself ({proc.returncode})'
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=grace_s)
        return 'SIGINT'
    except subprocess.TimeoutExpired:
        proc.kill()
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            return 'SIGKILL sent; it had not exited'
        return f'SIGKILL (no exit {grace_s:g} s after SIGINT)'


#: The node's parameters for the bench's compressed topics.
COMPRESSED_PARAMS = ('color_transport:=compressed', 'depth_transport:=compressedDepth')


def run(cache: Path, *, rates: tuple[int, ...] = RATES, seconds: float = 4.0,
        node_params: tuple[str, ...] = (), compressed: bool = False) -> dict[str, Any]:
    """The sweep for both subjects; ``node_params``: extra ``name:=value`` parameters for the node. With
    ``compressed``, the node is also measured on the same frames sent as jpeg and compressedDepth, in the same run."""
    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.bag import read_frames
    from p2r_ros.io.demo_source import load_demo

    cache.mkdir(parents=True, exist_ok=True)
    demo_bag, rollout_bag = ensure_frames(cache)
    demo_npz = save_demo(load_demo(demo_bag, scorer_config()), cache / 'latency_demo.npz')
    frames = read_frames(rollout_bag)
    bench = Bench(frames)
    try:
        baseline = measure('bare_subscriber', bench, demo_npz, rates, seconds)
        node = measure('node', bench, demo_npz, rates, seconds, node_params)
    finally:
        bench.close()
    packed = None
    if compressed:
        bench = Bench(frames, compressed=True)
        try:
            packed = measure('node', bench, demo_npz, rates, seconds, (*node_params, *COMPRESSED_PARAMS))
        finally:
            bench.close()
    b30, n30 = baseline['rates'][rates[0]], node['rates'][rates[0]]
    return {'image': '640x480 rgb8 + 32FC1 depth + camera_info', 'seconds_per_rate': seconds,
            'node_params': list(node_params),
            'baseline': baseline, 'node': node,
            'rate_ratio': node['max_sustained_hz'] / max(1, baseline['max_sustained_hz']),
            'p99_over_baseline_ms_at_30hz': n30.get('p99_ms', float('nan')) - b30.get('p99_ms', float('nan')),
            **({} if packed is None else {
                'node_compressed': packed,
                'compressed_rate_ratio_to_raw_node': packed['max_sustained_hz'] / max(1, node['max_sustained_hz']),
                'compressed_p99_over_raw_node_ms_at_30hz':
                    packed['rates'][rates[0]].get('p99_ms', float('nan')) - n30.get('p99_ms', float('nan'))})}


class _NullSink:
    """A :class:`p2r_ros.live.Sink` that keeps nothing (the bench times the pipeline, not the publishers)."""

    def reward(self, scored: Any) -> None:
        pass

    def episode_return(self, value: float) -> None:
        pass

    def log(self, level: str, text: str) -> None:
        pass


def node_path(cache: Path, repeats: int = 3) -> dict[str, Any]:
    """Per-frame cost of the node's receive and worker path on the 640x480 RGB-D rollout, no DDS.

    Times rclpy's deserialisation of the colour and depth messages against :func:`image_from_cdr` on the
    same bytes; then the node's own pipeline (:class:`p2r_ros.live.LivePipeline`, its worker driven in this
    thread) in an episode: what the executor thread does per frame (``receive_ms``: camera_info, colour and
    depth handed over as serialized messages, parsed, paired and queued) and what the worker does
    (``worker_ms``: convert and score), with Lucas-Kanade on a window around the points (the default) and
    on the whole frame. Every repeat's figure is reported (lists) with their median.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import save_demo
    from p2r_ros.core.episode import EpisodeScorer
    from p2r_ros.core.track import LucasKanadeTracker
    from p2r_ros.io import images
    from p2r_ros.io.bag import read_frames
    from p2r_ros.io.demo_source import load_demo
    from p2r_ros.live import LivePipeline

    cache.mkdir(parents=True, exist_ok=True)
    demo_bag, rollout_bag = ensure_frames(cache)
    cfg = scorer_config()
    demo_npz = save_demo(load_demo(demo_bag, cfg), cache / 'node_path_demo.npz')
    frames = read_frames(rollout_bag)
    K = frames[0].K

    def serialized(arr: np.ndarray, enc: str, stamp_ns: int, frame_id: str) -> bytes:
        f = images.image_fields(arr, enc)
        msg = Image(height=f['height'], width=f['width'], encoding=enc, is_bigendian=0, step=f['step'], data=f['data'])
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = frame_id
        return serialize_message(msg)

    raw = [(serialized(f.rgb, 'rgb8', f.stamp_ns, f.camera_frame), serialized(f.depth, '32FC1', f.stamp_ns,
                                                                             f.camera_frame)) for f in frames]

    def per_frame_ms(fn: Any) -> list[float]:
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for pair in raw:
                fn(pair)
            runs.append(1e3 * (time.perf_counter() - t0) / len(raw))
        return runs

    class WholeFrameLK(LucasKanadeTracker):
        def roi(self, points: np.ndarray, w: int, h: int) -> tuple[int, int, int, int]:
            return 0, 0, w, h

    def whole_frame(demo: Any, config: Any) -> EpisodeScorer:
        return EpisodeScorer(demo, config, tracker=WholeFrameLK(
            window_px=config.lk_window_px, levels=config.lk_levels, fb_threshold_px=config.lk_fb_threshold_px,
            agent_mask_dilate_px=config.agent_mask_dilate_px, use_agent_mask=config.agent_occlusion))

    def pipeline_ms(factory: Any) -> tuple[list[float], list[float]]:
        receive, work = [], []
        for _ in range(repeats):  # a fresh pipeline each time: the stamps start again
            p = LivePipeline({'demo_path': str(demo_npz)}, sink=_NullSink(), threaded=False, scorer_factory=factory)
            try:
                if not p.wait_for_demo():
                    msg = f'the node-path demo did not load: {p.demo_error}'
                    raise P2RError(msg)
                p.camera_info(K)
                p.push('color', raw[0][0])
                p.push('depth', raw[0][1])
                answer = p.start_episode()  # the start (matching) is left out: `p2r-bench latency` times it
                if not answer.success:
                    raise P2RError(answer.message)
                t_in = t_work = 0.0
                for c, d in raw[1:]:
                    t0 = time.perf_counter()
                    p.camera_info(K)
                    p.push('color', c)
                    p.push('depth', d)
                    t1 = time.perf_counter()
                    p.process_queued()
                    t_in, t_work = t_in + t1 - t0, t_work + time.perf_counter() - t1
                answer = p.end_episode()
                if not answer.message.endswith(f'over {len(raw)} frames'):
                    raise P2RError(f'the node path lost frames: {answer.message}')
            finally:
                p.close()
            receive.append(1e3 * t_in / (len(raw) - 1))
            work.append(1e3 * t_work / (len(raw) - 1))
        return receive, work

    out: dict[str, Any] = {'frames': len(frames), 'image': '640x480 rgb8 + 32FC1', 'repeats': repeats,
                           'points': load_demo(demo_npz, cfg).num_points}
    out['rclpy_deserialize_ms'] = per_frame_ms(lambda p: (deserialize_message(p[0], Image),
                                                          deserialize_message(p[1], Image)))
    out['image_from_cdr_ms'] = per_frame_ms(lambda p: (images.image_from_cdr(p[0]), images.image_from_cdr(p[1])))
    out['receive_ms'], out['worker_ms_lk_window'] = pipeline_ms(EpisodeScorer)
    _, out['worker_ms_lk_whole_frame'] = pipeline_ms(whole_frame)
    median = {k: float(np.median(v)) for k, v in out.items() if isinstance(v, list)}
    out['median'] = median
    out['deserialize_ratio'] = median['image_from_cdr_ms'] / median['rclpy_deserialize_ms']
    out['worker_ratio_window_to_whole_frame'] = median['worker_ms_lk_window'] / median['worker_ms_lk_whole_frame']
    return out


def view_start(cache: Path, repeats: int = 5) -> dict[str, Any]:
    """Episode start at 640x480 on the CPU, as the node's worker does it: the rollout of the demo's own camera
    (the baseline, ``same_camera``) against one from corner2, a calibrated camera of another pose. There, the
    first start on that pose moves the demo into its view (``other_camera_first``: rendered and cached per
    pose), later ones take it from the cache (``other_camera_cached``). Every repeat is reported, with medians
    and their ratios to the baseline."""
    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import prepare_demo
    from p2r_ros.core.episode import EpisodeScorer
    from p2r_ros.io.bag import read_frames
    from p2r_ros.sim.dataset import build_dataset
    from p2r_ros.sim.recorder import EpisodeSpec

    demo_bag, rollout_bag = ensure_frames(cache)
    other_bag = cache / 'latency_rollout_corner2_640x480'
    spec = EpisodeSpec(task='drawer-open-v3', out=str(other_bag), seed=2, mode='expert', camera='corner2', width=640,
                       height=480, stride=4, max_steps=120, depth_encoding='32FC1')
    errors = [r['error'] for r in build_dataset([spec], cache, workers=1, log=lambda line: None) if 'error' in r]
    if errors:
        raise P2RError(f'recording the corner2 rollout failed: {errors[0]}')
    cfg = scorer_config()
    demo = prepare_demo(read_frames(demo_bag), cfg)
    same, other = read_frames(rollout_bag)[0], read_frames(other_bag)[0]

    def start_ms(scorer: EpisodeScorer, frame: Any) -> float:
        t0 = time.perf_counter()
        scorer.start(frame)
        ms = 1e3 * (time.perf_counter() - t0)
        scorer.abort()
        return ms

    EpisodeScorer(demo, cfg).warm_up()
    out: dict[str, Any] = {'image': '640x480', 'repeats': repeats, 'points': demo.num_points,
                           'same_camera': [], 'other_camera_first': [], 'other_camera_cached': []}
    for _ in range(repeats):
        scorer = EpisodeScorer(demo, cfg)
        out['same_camera'].append(start_ms(scorer, same))
        out['other_camera_first'].append(start_ms(scorer, other))
        out['other_camera_cached'].append(start_ms(scorer, other))
    median = {k: float(np.median(v)) for k, v in out.items() if isinstance(v, list)}
    out['median'] = median
    out['ratio_to_same_camera'] = {k: median[k] / median['same_camera'] for k in median if k != 'same_camera'}
    return out

