"""What an oversized camera frame costs the node's services (``p2r-bench big-frame``).

A camera set to a far higher resolution than the node allows (``max_image_pixels``, 4 MP by default) sends
frames of tens of megabytes. The node refuses them by their header (``image_from_cdr`` reads the size from the
serialized message, which it subscribes to with ``raw=True``), so that the executor thread does no pixel work:
only the middleware's copy of the message. The bench publishes such frames while it calls a service in a loop,
and times each call's round trip, for three subjects run one after the other as their own processes:

- ``node``: ``reward_node`` (its ``~/end_episode`` outside an episode; a frame it refuses is counted in
  ``/diagnostics``' ``rejected``);
- ``bare_subscriber``: an rclpy node with an ``Image`` subscription (deserialized, rclpy's default) and a
  ``Trigger`` service, the floor of a plain node;
- ``bare_subscriber_raw``: the same with ``raw=True``, the floor of any node that reads the message at all.

Each subject's calls are timed first with no frames (``idle``), then while the frames come (``frames``).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.bench.latency import REMAPS, ensure_frames, node_command, spin_until_stopped, stop_process

SERVICES = {'node': '/p2r_reward/end_episode', 'bare_subscriber': '/p2r_bare/trigger',
            'bare_subscriber_raw': '/p2r_bare/trigger'}


def bare_main(raw: bool) -> None:
    """A plain rclpy node: an Image subscription on ``color/image_raw`` and a Trigger service (``~/trigger``)."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image
    from std_srvs.srv import Trigger

    rclpy.init()
    node = rclpy.create_node('p2r_bare')
    seen = [0]

    def on_image(_msg: Any) -> None:
        seen[0] += 1

    def answer(_req: Any, res: Any) -> Any:
        res.success, res.message = True, f'{seen[0]} images'
        return res

    node.create_subscription(Image, 'color/image_raw', on_image, qos_profile_sensor_data, raw=raw)
    node.create_service(Trigger, '~/trigger', answer)
    spin_until_stopped(node)


def publisher_main(width: int, height: int, frames: int, rate: float, frame_id: str) -> None:
    """Publish ``frames`` rgb8 images of ``width`` x ``height`` on ``/camera/color/image_raw`` at ``rate`` Hz, once
    a subscriber is there (its own process: serializing tens of megabytes would stall the timing process)."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node('p2r_big_frame_publisher')
    pub = node.create_publisher(Image, '/camera/color/image_raw',
                                QoSProfile(depth=2, reliability=ReliabilityPolicy.BEST_EFFORT))
    rng = np.random.default_rng(0)
    msg = Image(height=height, width=width, encoding='rgb8', is_bigendian=0, step=width * 3,
                data=rng.integers(0, 256, height * width * 3, dtype=np.uint8).tobytes())
    msg.header.frame_id = frame_id
    deadline = time.monotonic() + 60
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    t0 = time.perf_counter()
    for i in range(frames):
        while time.perf_counter() < t0 + i / rate:
            time.sleep(0.002)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        pub.publish(msg)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()


def _summary(ms: list[float]) -> dict[str, Any]:
    a = np.asarray(ms, float)
    if not a.size:
        return {'calls': 0}
    return {'calls': int(a.size), 'p50_ms': float(np.median(a)), 'p99_ms': float(np.percentile(a, 99)),
            'max_ms': float(a.max()), 'over_50_ms': int((a > 50).sum())}


class _Caller:
    """This process's node: the frame publisher and a client that times service calls, spun on a thread."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('p2r_big_frame_bench', context=self.ctx)
        #: The node's latest /diagnostics values (its counters).
        self.diagnostics: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self._stop = False
        self._spin = threading.Thread(target=self._spinner, daemon=True)
        self._spin.start()

    def _on_diagnostics(self, msg: Any) -> None:
        for status in msg.status:
            if 'p2r' in status.name:
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def _spinner(self) -> None:
        while not self._stop:
            self.ex.spin_once(timeout_sec=0.01)

    def call_ms(self, client: Any, timeout_s: float = 30.0) -> float:
        from std_srvs.srv import Trigger

        t0 = time.perf_counter()
        fut = client.call_async(Trigger.Request())
        deadline = time.monotonic() + timeout_s
        while not fut.done() and time.monotonic() < deadline:
            time.sleep(0.0005)
        return (time.perf_counter() - t0) * 1e3 if fut.done() else float('nan')

    def close(self) -> None:
        self._stop = True
        self._spin.join(timeout=2)
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


def measure(subject: str, caller: _Caller, publisher: list[str], demo_npz: Path, *, frames: int,
            idle_calls: int) -> dict[str, Any]:
    """One subject: its service's round trips idle, then while ``publisher`` (a command) sends the frames."""
    from std_srvs.srv import Trigger

    if subject == 'node':
        cmd = node_command(demo_npz)
    else:
        code = f'from p2r_ros.bench.bigframe import bare_main; bare_main({subject == "bare_subscriber_raw"})'
        cmd = [sys.executable, '-c', code, '--ros-args', *REMAPS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    client = caller.node.create_client(Trigger, SERVICES[subject])
    out: dict[str, Any] = {}
    try:
        if not client.wait_for_service(timeout_sec=120):
            return {'error': f'{SERVICES[subject]} did not come up within 120 s'}
        caller.call_ms(client)  # the first call sets up the connection
        out['idle'] = _summary([caller.call_ms(client) for _ in range(idle_calls)])
        busy: list[float] = []
        stop = threading.Event()

        def keep_calling() -> None:
            while not stop.is_set():
                busy.append(caller.call_ms(client))

        t = threading.Thread(target=keep_calling, daemon=True)
        t.start()
        pub = subprocess.Popen(publisher, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            _, err = pub.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            stop_process(pub)
            err = 'the publisher did not finish within 300 s'
        time.sleep(1.0)
        stop.set()
        t.join(timeout=60)
        out['frames'] = _summary(busy)
        if pub.returncode:
            out['publisher_error'] = err.strip().splitlines()[-1:] if err else pub.returncode
        if subject == 'node':
            deadline = time.monotonic() + 10  # /diagnostics comes once a second
            while time.monotonic() < deadline and caller.diagnostics.get('frames_in', '0') != str(frames):
                time.sleep(0.1)
            out['node_counters'] = {k: caller.diagnostics.get(k) for k in
                                    ('frames_in', 'frames_rejected_size', 'frames_processed', 'last_problem')}
    finally:
        caller.node.destroy_client(client)
        out['stop'] = stop_process(proc)
    return out


def run(cache: Path, *, width: int = 4000, height: int = 3000, frames: int = 20, rate: float = 2.0,
        idle_calls: int = 40) -> dict[str, Any]:
    """Every subject, with ``frames`` rgb8 images of ``width`` x ``height`` at ``rate`` Hz."""
    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.bag import read_frames
    from p2r_ros.io.demo_source import load_demo

    cache.mkdir(parents=True, exist_ok=True)
    demo_bag, rollout_bag = ensure_frames(cache)
    demo_npz = save_demo(load_demo(demo_bag, scorer_config()), cache / 'latency_demo.npz')
    frame_id = read_frames(rollout_bag)[0].camera_frame  # the demo's camera: a frame the node would pair
    publisher = [sys.executable, '-c', 'from p2r_ros.bench.bigframe import publisher_main; '
                 f'publisher_main({width}, {height}, {frames}, {rate}, {frame_id!r})']
    caller = _Caller()
    try:
        subjects = {s: measure(s, caller, publisher, demo_npz, frames=frames, idle_calls=idle_calls)
                    for s in ('bare_subscriber', 'bare_subscriber_raw', 'node')}
    finally:
        caller.close()
    mb = height * width * 3 / 1e6
    return {'image': f'{width}x{height} rgb8 ({mb:.0f} MB)', 'frames': frames, 'rate_hz': rate, **subjects}
