"""``p2r-bench soak``: the node in one long episode, fed 640x480 RGB-D at a steady rate, watched for growth and loss.

The bench process publishes the 640x480 rollout of the latency bench (colour ``rgb8``, depth ``32FC1``,
camera_info, stamped with the wall clock) in a loop at ``rate`` Hz to ``reward_node`` running as its own
process, in one episode, for ``seconds``. Every ``interval_s`` and at the end it prints: the node's resident
memory (``VmRSS``), the rewards received against the frames sent, the latency (receipt of the i-th reward
minus the stamp of the i-th frame; meaningful while no frame is lost), the node's own counters from
``/diagnostics``, and at the end the episode return (the end answer and the latched ``~/episode_return``)
against the mean of every reward received. Figures, never assertions: ``docs/performance.md`` holds them.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from p2r_ros.bench.latency import Bench, _latency, ensure_frames, node_command, start_on_fresh_frame, stop_process
from p2r_ros.errors import P2RError

#: The node's parameters in the soak: 3-D points, so that depth is paired and lifted every frame.
SOAK_NODE_PARAMS = ('point_dims:=auto',)
COUNTERS = ('frames_in', 'frames_processed', 'frames_dropped', 'frames_rejected', 'camera_pauses',
            'latency_ms_p50', 'latency_ms_p99')


def rss_mb(pid: int) -> float:
    """The resident memory of process ``pid`` (MB), from ``/proc``."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    msg = f'no VmRSS for process {pid}'
    raise P2RError(msg)


def run(cache: Path, *, seconds: float, rate: float = 30.0, interval_s: float = 60.0,
        node_params: tuple[str, ...] = SOAK_NODE_PARAMS, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The soak; returns the samples and the final figures (and logs a line per interval)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float32

    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.bag import read_frames
    from p2r_ros.io.demo_source import load_demo

    cache.mkdir(parents=True, exist_ok=True)
    demo_bag, rollout_bag = ensure_frames(cache)
    demo_npz = save_demo(load_demo(demo_bag, scorer_config(point_dims='auto')), cache / 'soak_demo.npz')
    bench = Bench(read_frames(rollout_bag))
    diag: dict[str, str] = {}
    returns: list[float] = []
    bench.node.create_subscription(DiagnosticArray, '/diagnostics',
                                   lambda m: diag.update({kv.key: kv.value for kv in m.status[0].values}), 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    bench.node.create_subscription(Float32, '/p2r_reward/episode_return', lambda m: returns.append(m.data), latched)
    proc = subprocess.Popen(node_command(demo_npz, node_params), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out: dict[str, Any] = {'image': '640x480 rgb8 + 32FC1 depth + camera_info', 'rate_hz': rate, 'seconds': seconds,
                           'node_params': list(node_params), 'samples': []}
    try:
        bench.wait_subscribers()
        time.sleep(1.0)
        bench.clear()
        answer = start_on_fresh_frame(bench)
        if not answer.message.startswith('episode started'):
            msg = f'the soak\'s episode did not start: {answer.message}'
            raise P2RError(msg)
        out['start'] = answer.message
        time.sleep(0.5)  # the start frame's reward
        stamps: list[int] = []
        t0 = time.perf_counter()
        next_report, i = interval_s, 0
        while True:
            elapsed = time.perf_counter() - t0
            if elapsed >= seconds:
                break
            wait = t0 + i / rate - time.perf_counter()
            if wait > 0:
                time.sleep(min(0.005, wait))
                continue
            stamps.append(bench.publish(i))
            i += 1
            if elapsed >= next_report:
                next_report += interval_s
                out['samples'].append(_sample(bench, proc.pid, stamps, elapsed, diag, log))
        time.sleep(2.0)  # the last rewards
        out['samples'].append(_sample(bench, proc.pid, stamps, time.perf_counter() - t0, diag, log))
        end = bench.call('/p2r_reward/end_episode')
        deadline = time.monotonic() + 5
        while not returns and time.monotonic() < deadline:
            time.sleep(0.05)
        out['final'] = _final(bench, stamps, out['samples'], end.message, returns, diag)
    finally:
        out['stop'] = stop_process(proc, grace_s=20.0)
        bench.close()
    f = out['final']
    log(f"final: {f['frames_sent']} frames sent, {f['rewards_received']} rewards received ({f['missing']} missing); "
        f"node RSS {f['rss_mb_at_1_min']:.1f} MB at 1 min, {f['rss_mb_at_end']:.1f} MB at the end "
        f"({f['rss_growth_after_1_min_pct']:+.2f}%); return {f['return_answer']} (end answer), "
        f"{f['return_latched']!r} (latched Float32), mean of the rewards received {f['mean_of_rewards']!r} "
        f"(latched - mean: {f['latched_minus_mean']!r})")
    return out


def _sample(bench: Bench, pid: int, stamps: list[int], elapsed: float, diag: dict[str, str],
            log: Callable[[str], None]) -> dict[str, Any]:
    with bench.lock:
        got = list(bench.received)
    sent = len(stamps)
    received = len(got) - 1  # the start frame's reward comes first
    window = slice(max(0, received - 1800), received)  # about the last minute at 30 Hz
    lat = _latency(stamps[window], got[1:][window])
    sample = {'t_s': round(elapsed, 1), 'rss_mb': rss_mb(pid), 'frames_sent': sent, 'rewards_received': received,
              **{f'latency_{k}': v for k, v in lat.items()}, 'node': {k: diag.get(k, '') for k in COUNTERS}}
    node = sample['node']
    log(f"[{elapsed:7.0f} s] node RSS {sample['rss_mb']:.1f} MB; rewards {received}/{sent} frames sent; latency "
        f"p50 {lat.get('p50_ms', float('nan')):.1f} ms, p99 {lat.get('p99_ms', float('nan')):.1f} ms (last "
        f"{window.stop - window.start} frames); node: in {node['frames_in']}, scored {node['frames_processed']}, "
        f"dropped {node['frames_dropped']}, rejected {node['frames_rejected']}, pauses {node['camera_pauses']}")
    return sample


def _final(bench: Bench, stamps: list[int], samples: list[dict[str, Any]], answer: str, returns: list[float],
           diag: dict[str, str]) -> dict[str, Any]:
    with bench.lock:
        values = list(bench.values)
        got = list(bench.received)
    at_1_min = next((s['rss_mb'] for s in samples if s['t_s'] >= 60.0), samples[0]['rss_mb'])
    end_rss = samples[-1]['rss_mb']
    ret = answer.split('episode return ')[1].split(' ')[0] if answer.startswith('episode return ') else ''
    mean = float(np.mean(np.asarray(values, np.float64))) if values else float('nan')
    return {'frames_sent': len(stamps), 'rewards_received': len(values) - 1, 'missing': len(stamps) - (len(values) - 1),
            'end_answer': answer, 'return_answer': ret, 'return_latched': returns[-1] if returns else None,
            'mean_of_rewards': mean, 'latched_minus_mean': (returns[-1] - mean) if returns else None,
            'rss_mb_at_1_min': at_1_min, 'rss_mb_at_end': end_rss,
            'rss_growth_after_1_min_pct': 100.0 * (end_rss - at_1_min) / at_1_min,
            **{f'latency_{k}': v for k, v in _latency(stamps, got[1:]).items()},
            'node': {k: diag.get(k, '') for k in COUNTERS}}
