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

RATES = (30, 60, 90, 120, 160, 200)


def echo_main() -> None:
    """The baseline: a bare rclpy subscriber to the same images, one Float32 out per colour+depth pair."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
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
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def ensure_frames(cache: Path) -> tuple[Path, Path]:
    """A 640x480 demo and rollout of drawer-open (recorded once into ``cache``)."""
    out = []
    for name, seed, mode in (('demo', 1, 'expert'), ('rollout', 2, 'expert')):
        bag = cache / f'latency_{name}_640x480'
        if not (bag / 'metadata.yaml').is_file():
            subprocess.run([sys.executable, '-m', 'p2r_ros.cli.sim', 'record', '--task', 'drawer-open-v3',
                            '--mode', mode, '--seed', str(seed), '--width', '640', '--height', '480',
                            '--stride', '4', '--max-steps', '120', '--depth-encoding', '32FC1', '--out', str(bag)],
                           check=True, capture_output=True)
        out.append(bag)
    return out[0], out[1]


class Bench:
    """Publisher and receiver in this process."""

    def __init__(self, frames: list[Any]) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import Float32

        from p2r_ros.io.images import image_fields

        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('p2r_latency_bench', context=self.ctx)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_rgb = self.node.create_publisher(Image, '/camera/color/image_raw', qos)
        self.pub_depth = self.node.create_publisher(Image, '/camera/depth/image_raw', qos)
        self.pub_info = self.node.create_publisher(CameraInfo, '/camera/color/camera_info', qos)
        self.msgs = []
        for f in frames:
            pair = []
            for arr, enc in ((f.rgb, 'rgb8'), (f.depth, '32FC1')):
                fl = image_fields(arr, enc)
                pair.append(Image(height=fl['height'], width=fl['width'], encoding=enc, is_bigendian=0,
                                  step=fl['step'], data=fl['data']))
            info = CameraInfo(height=f.rgb.shape[0], width=f.rgb.shape[1], k=[float(x) for x in f.K.ravel()])
            self.msgs.append((pair[0], pair[1], info))
        self.received: list[int] = []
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

    def publish(self, i: int) -> int:
        rgb, depth, info = self.msgs[i % len(self.msgs)]
        ns = time.time_ns()
        for m in (info, rgb, depth):
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        self.pub_info.publish(info)
        self.pub_rgb.publish(rgb)
        self.pub_depth.publish(depth)
        return ns

    def clear(self) -> None:
        with self.lock:
            self.received.clear()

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


def _latency(stamps: list[int], got: list[int]) -> dict[str, float]:
    k = min(len(stamps), len(got))
    lat = (np.array(got[:k]) - np.array(stamps[:k])) / 1e6
    return {'p50_ms': float(np.percentile(lat, 50)), 'p99_ms': float(np.percentile(lat, 99))} if k else {}


def measure(subject: str, bench: Bench, demo_npz: Path, rates: tuple[int, ...], seconds: float,
            node_params: tuple[str, ...] = ()) -> dict[str, Any]:
    remaps = [x for t in ('color/image_raw', 'depth/image_raw', 'color/camera_info')
              for x in ('-r', f'{t}:=/camera/{t}')]
    if subject == 'node':
        cmd = [sys.executable, '-m', 'p2r_ros.node', '--ros-args', '-p', f'demo_path:={demo_npz}',
               '-p', 'use_agent_mask_topic:=false', *[x for p in node_params for x in ('-p', p)], *remaps]
    else:
        cmd = [sys.executable, '-c', 'from p2r_ros.bench.latency import echo_main; echo_main()', '--ros-args', *remaps]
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
                deadline = time.monotonic() + 20
                while True:
                    bench.publish(0)
                    time.sleep(0.2)
                    r = bench.call('/p2r_reward/start_episode')
                    if r.success or time.monotonic() > deadline:
                        break
                starts.append(float(r.message.split(' in ')[-1].split(' ms')[0]) if r.success else float('nan'))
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
        proc.terminate()
        proc.wait(timeout=10)
    return out


def run(cache: Path, *, rates: tuple[int, ...] = RATES, seconds: float = 4.0,
        node_params: tuple[str, ...] = ()) -> dict[str, Any]:
    """The sweep for both subjects; ``node_params``: extra ``name:=value`` parameters for the node."""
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
    b30, n30 = baseline['rates'][rates[0]], node['rates'][rates[0]]
    return {'image': '640x480 rgb8 + 32FC1 depth + camera_info', 'seconds_per_rate': seconds,
            'node_params': list(node_params),
            'baseline': baseline, 'node': node,
            'rate_ratio': node['max_sustained_hz'] / max(1, baseline['max_sustained_hz']),
            'p99_over_baseline_ms_at_30hz': n30.get('p99_ms', float('nan')) - b30.get('p99_ms', float('nan'))}


def node_path(cache: Path, repeats: int = 3) -> dict[str, Any]:
    """Per-frame cost of the node's receive and worker path on the 640x480 RGB-D rollout, no DDS.

    Times rclpy's deserialisation of the colour and depth messages against :func:`image_from_cdr`
    on the same bytes, and the worker's convert-and-score (``RewardNode._to_frame`` + ``step``)
    with Lucas-Kanade on a window around the points (the default) and on the whole frame.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    from p2r_ros.config import scorer_config
    from p2r_ros.core.episode import EpisodeScorer
    from p2r_ros.core.track import LucasKanadeTracker, make_tracker
    from p2r_ros.core.types import Frame
    from p2r_ros.io import images
    from p2r_ros.io.bag import read_frames
    from p2r_ros.io.demo_source import load_demo

    cache.mkdir(parents=True, exist_ok=True)
    demo_bag, rollout_bag = ensure_frames(cache)
    cfg = scorer_config()
    demo = load_demo(demo_bag, cfg)
    frames = read_frames(rollout_bag)
    K = frames[0].K

    def serialized(arr: np.ndarray, enc: str) -> bytes:
        f = images.image_fields(arr, enc)
        return serialize_message(Image(height=f['height'], width=f['width'], encoding=enc, is_bigendian=0,
                                       step=f['step'], data=f['data']))

    raw = [(serialized(f.rgb, 'rgb8'), serialized(f.depth, '32FC1')) for f in frames]

    def per_frame_ms(fn: Any) -> float:
        best = float('inf')
        for _ in range(repeats):
            t0 = time.perf_counter()
            for i, pair in enumerate(raw):
                fn(i, pair)
            best = min(best, (time.perf_counter() - t0) / len(raw))
        return 1e3 * best

    out: dict[str, Any] = {'frames': len(frames), 'image': '640x480 rgb8 + 32FC1', 'points': demo.num_points}
    out['rclpy_deserialize_ms'] = per_frame_ms(lambda i, p: (deserialize_message(p[0], Image),
                                                            deserialize_message(p[1], Image)))
    out['image_from_cdr_ms'] = per_frame_ms(lambda i, p: (images.image_from_cdr(p[0]), images.image_from_cdr(p[1])))
    parsed = [(images.image_from_cdr(c), images.image_from_cdr(d)) for c, d in raw]

    class WholeFrameLK(LucasKanadeTracker):
        def roi(self, points: np.ndarray, w: int, h: int) -> tuple[int, int, int, int]:
            return 0, 0, w, h

    for label, tracker in (('window', make_tracker(cfg)),
                           ('whole_frame', WholeFrameLK(window_px=cfg.lk_window_px, levels=cfg.lk_levels,
                                                        fb_threshold_px=cfg.lk_fb_threshold_px,
                                                        use_agent_mask=cfg.agent_occlusion))):
        scorer = EpisodeScorer(demo, cfg, tracker=tracker)

        def to_frame(i: int) -> Frame:
            c, d = parsed[i]
            return Frame(rgb=images.color_to_rgb(c), depth=images.depth_to_metres(d), K=K, stamp_ns=i + 1).validated()

        best = float('inf')
        for _ in range(repeats):  # the start (matching) is left out: it is timed by `p2r-bench latency`
            scorer.abort()
            scorer.start(to_frame(0))
            t0 = time.perf_counter()
            for i in range(1, len(parsed)):
                scorer.step(to_frame(i))
            best = min(best, (time.perf_counter() - t0) / (len(parsed) - 1))
        out[f'worker_ms_lk_{label}'] = 1e3 * best
    out['deserialize_ratio'] = out['image_from_cdr_ms'] / out['rclpy_deserialize_ms']
    out['worker_ratio_window_to_whole_frame'] = out['worker_ms_lk_window'] / out['worker_ms_lk_whole_frame']
    return out
