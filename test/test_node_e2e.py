"""End to end over real DDS (loopback): the node and p2r-play run as their own processes."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import rclpy
from conftest import BAGS, ROOT
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from p2r_ros.config import scorer_config
from p2r_ros.core import EpisodeScorer, load_demo_npz, save_demo
from p2r_ros.io.bag import read_frames
from p2r_ros.io.demo_source import load_demo

TASK = 'drawer-open-v3'
CAMERA = ['/camera/color/image_raw', '/camera/depth/image_raw', '/camera/color/camera_info']  # what the node subscribes
#: An armed episode waits for its first frame longer than the default 10 s: on a loaded machine the player's first
#: frame can come later than that (the tests wait on events; their deadlines only bound a hang).
PATIENT = ['-p', 'start_timeout_s:=120.0']
NODE = [sys.executable, '-m', 'p2r_ros.node', '--ros-args', *PATIENT]
#: For the tests that publish colour alone: the defaults pair depth with it for a demo that knows its objects.
COLOUR_ONLY = ['-p', 'use_depth:=false']
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
REMAPS = ['-r', 'color/image_raw:=/camera/color/image_raw', '-r', 'depth/image_raw:=/camera/depth/image_raw',
          '-r', 'color/camera_info:=/camera/color/camera_info', '-r', 'agent_mask:=/camera/agent_mask',
          '-r', 'camera_pose:=/camera/camera_pose']


@pytest.fixture(scope='module')
def demo_npz(tmp_path_factory):
    path = tmp_path_factory.mktemp('e2e') / 'demo.npz'
    save_demo(load_demo(BAGS / TASK / 'demo_00', scorer_config()), path)
    return path


@pytest.fixture(scope='module')
def node_process(demo_npz, tmp_path_factory):
    log = (tmp_path_factory.mktemp('node_log') / 'node.log').open('w')
    proc = subprocess.Popen([*NODE, '-p', f'demo_path:={demo_npz}',
                             *REMAPS], env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT, text=True)
    proc.log_path = log.name
    yield proc
    proc.terminate()  # only the process this test started
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope='module')
def client():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('e2e_client', context=ctx)
    node.executor_ = SingleThreadedExecutor(context=ctx)
    node.executor_.add_node(node)
    node.diagnostics = []
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: node.diagnostics.append(
        {kv.key: kv.value for kv in m.status[0].values}), 10)
    yield node
    node.executor_.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=ctx)


def _call(node, cli, timeout=60.0):
    fut = cli.call_async(Trigger.Request())
    node.executor_.spin_until_future_complete(fut, timeout_sec=timeout)
    assert fut.done(), 'service call timed out'
    return fut.result()


def _start_when_ready(node, cli, timeout=120.0):
    """``~/start_episode`` until it succeeds: the node answers 'the demo is loading' until its demo is ready. A call
    that gets no answer is made again (a request sent as the service is being matched can be lost, and so can its
    answer), within ``timeout`` in all. After a call with no answer, 'an episode is already armed' means that the lost
    call armed it. Returns the answer that armed or started the episode."""
    deadline = time.monotonic() + timeout
    unanswered = False
    while True:
        fut = cli.call_async(Trigger.Request())
        node.executor_.spin_until_future_complete(fut, timeout_sec=min(20.0, max(0.1, deadline - time.monotonic())))
        if not fut.done():
            cli.remove_pending_request(fut)
            unanswered = True
        elif fut.result().success:
            return fut.result()
        elif unanswered and fut.result().message.startswith('an episode is already armed'):
            return fut.result()
        else:
            assert 'the demo is loading' in fut.result().message, fut.result().message
        assert time.monotonic() < deadline, 'the node did not start an episode: ' + (
            fut.result().message if fut.done() else 'no answer')
        time.sleep(0.2)


def _play_episode(client, bag):
    rewards, returns = [], []
    s1 = client.create_subscription(Float32, '/p2r_reward/reward', lambda m: rewards.append(m.data), 500)
    s2 = None
    start = client.create_client(Trigger, '/p2r_reward/start_episode')
    end = client.create_client(Trigger, '/p2r_reward/end_episode')
    assert start.wait_for_service(timeout_sec=120) and end.wait_for_service(timeout_sec=120)
    r = _start_when_ready(client, start)  # 'loading' until the demo is ready, then armed: the next frame starts it
    assert r.message.startswith(('episode armed: no frame', 'an episode is already armed')), r.message
    # The bag's camera pose first (latched): the node then sees the demo from the rollout's camera, as offline.
    player = subprocess.Popen([sys.executable, '-m', 'p2r_ros.cli.play', str(bag), '--rate', '0.5',
                               '--topics', *CAMERA, '--camera-pose', '/camera/camera_pose'],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while player.poll() is None:
            client.executor_.spin_once(timeout_sec=0.05)
        out = player.stdout.read()
        assert player.returncode == 0, out
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            client.executor_.spin_once(timeout_sec=0.05)
        r = _call(client, end)
        assert r.success, r.message
        # ``ros2 topic echo --once`` after the end: the return is latched, a late subscriber gets it
        s2 = client.create_subscription(Float32, '/p2r_reward/episode_return', lambda m: returns.append(m.data), LATCHED)
        t_end = time.monotonic() + 5.0
        while not returns and time.monotonic() < t_end:
            client.executor_.spin_once(timeout_sec=0.05)
    finally:
        if player.poll() is None:
            player.kill()
        client.destroy_subscription(s1)
        if s2 is not None:
            client.destroy_subscription(s2)
        client.destroy_client(start)
        client.destroy_client(end)
    return rewards, returns


@pytest.mark.slow
def test_live_rewards_match_offline_and_rank_success_first(node_process, client, demo_npz):
    scorer = EpisodeScorer(load_demo_npz(demo_npz), scorer_config())
    results = {}
    for name in ('rollout_000', 'rollout_001'):  # success, failure (see bags/README.md)
        bag = BAGS / TASK / name
        frames = read_frames(bag)
        rewards, returns = _play_episode(client, bag)
        assert node_process.poll() is None, open(node_process.log_path).read()
        diag = client.diagnostics[-1] if client.diagnostics else {}
        assert len(rewards) == len(frames), (f'{len(rewards)} rewards for {len(frames)} frames played; '
                                             f'node diagnostics {diag}; node log:\n' + open(node_process.log_path).read())
        offline = scorer.score(frames)
        assert len(returns) == 1
        assert rewards == pytest.approx(list(offline.rewards), abs=1e-6)  # Float32 on the wire
        assert returns[0] == pytest.approx(offline.episode_return, abs=1e-6)
        results[name] = returns[0]
    assert results['rollout_000'] > results['rollout_001']


@pytest.mark.slow
@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_a_signal_mid_episode_ends_the_episode_and_the_node_exits_0(demo_npz, client, sig, tmp_path):
    import signal

    from rosmsgs import image
    from sensor_msgs.msg import Image

    frames = read_frames(BAGS / TASK / 'rollout_000')[:10]
    log = (tmp_path / 'node.log').open('w')
    proc = subprocess.Popen([*NODE, '-p', f'demo_path:={demo_npz}', *COLOUR_ONLY,
                             '-r', '__node:=p2r_signalled', *REMAPS], env=dict(os.environ), stdout=log,
                            stderr=subprocess.STDOUT, text=True)
    rewards, returns = [], []
    subs = [client.create_subscription(Float32, '/p2r_signalled/reward', lambda m: rewards.append(m.data), 100),
            client.create_subscription(Float32, '/p2r_signalled/episode_return', lambda m: returns.append(m.data),
                                       LATCHED)]
    pub = client.create_publisher(Image, CAMERA[0], 10)
    start = client.create_client(Trigger, '/p2r_signalled/start_episode')
    try:
        assert start.wait_for_service(timeout_sec=120)
        _start_when_ready(client, start)
        while pub.get_subscription_count() == 0:
            client.executor_.spin_once(timeout_sec=0.05)
        deadline = time.monotonic() + 120
        for i, f in enumerate(frames, start=1):  # each frame once the last one is scored
            pub.publish(image(f.rgb, 'rgb8', f.stamp_ns, f.camera_frame))
            while len(rewards) < i and time.monotonic() < deadline:
                client.executor_.spin_once(timeout_sec=0.05)
        assert len(rewards) == len(frames), open(log.name).read()
        proc.send_signal(getattr(signal, sig))
        deadline = time.monotonic() + 60
        while (proc.poll() is None or not returns) and time.monotonic() < deadline:
            client.executor_.spin_once(timeout_sec=0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for s in subs:
            client.destroy_subscription(s)
        client.destroy_publisher(pub)
        client.destroy_client(start)
    text = open(log.name).read()
    assert proc.returncode == 0, text
    assert f'{sig} received; the episode is ended before the node stops: episode return ' in text, text
    assert f'over {len(frames)} frames' in text
    assert returns == [pytest.approx(sum(rewards) / len(rewards), abs=1e-6)]


@pytest.mark.slow
def test_faults_mid_episode_publisher_killed_camera_stopped_demo_changed(demo_npz, client, tmp_path):
    """While an episode runs, the camera's publisher is killed and another started, the camera stops for 5 s,
    and a demo change is requested: the services keep answering, the episode goes on, the counters say so."""
    import shutil
    import signal

    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    name = '/p2r_faults'
    other = tmp_path / 'other_demo.npz'
    shutil.copy(demo_npz, other)
    log = (tmp_path / 'node.log').open('w')
    node = subprocess.Popen([*NODE, '-p', f'demo_path:={demo_npz}', *COLOUR_ONLY,
                             '-r', '__node:=p2r_faults', *REMAPS], env=dict(os.environ), stdout=log,
                            stderr=subprocess.STDOUT, text=True)
    camera_cmd = [sys.executable, str(ROOT / 'test' / 'camera_publisher.py'), str(BAGS / TASK / 'rollout_000')]
    camera_env = dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS='UDPv4')  # a SIGKILL leaves no shared-memory files
    rewards, diagnostics, cameras = [], [], []
    subs = [client.create_subscription(Float32, f'{name}/reward', lambda m: rewards.append(m.data), 100),
            client.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diagnostics.extend(
                {kv.key: kv.value for kv in s.values} for s in m.status if s.name.startswith('p2r_faults')), 10)]
    start = client.create_client(Trigger, f'{name}/start_episode')
    end = client.create_client(Trigger, f'{name}/end_episode')
    params = client.create_client(SetParameters, f'{name}/set_parameters')

    def spin(seconds=0.0, until=lambda: False, timeout=120.0):
        t_end, deadline = time.monotonic() + seconds, time.monotonic() + timeout
        while (time.monotonic() < t_end or (seconds == 0 and not until())) and time.monotonic() < deadline:
            client.executor_.spin_once(timeout_sec=0.05)
        assert seconds or until(), f'timed out; node log:\n{open(log.name).read()}'

    def more_rewards(n):
        target = len(rewards) + n
        spin(until=lambda: len(rewards) >= target)

    try:
        assert start.wait_for_service(timeout_sec=120) and params.wait_for_service(timeout_sec=120)
        _start_when_ready(client, start)
        cameras.append(subprocess.Popen(camera_cmd, env=camera_env))
        more_rewards(20)
        cameras[0].send_signal(signal.SIGKILL)  # the publisher dies
        cameras[0].wait()
        spin(1.5)
        r = _call(client, start)
        assert not r.success and r.message == 'an episode is already running; call ~/end_episode first'
        cameras.append(subprocess.Popen(camera_cmd, env=camera_env))  # and another takes over
        more_rewards(20)
        cameras[1].send_signal(signal.SIGSTOP)  # the camera stops for 5 s
        spin(1.0)
        req = SetParameters.Request(parameters=[Parameter('demo_path', value=str(other)).to_parameter_msg()])
        fut = params.call_async(req)
        spin(until=fut.done)
        assert fut.result().results[0].successful, fut.result().results[0].reason
        assert not _call(client, start).success  # still running, still answering
        spin(4.0)
        cameras[1].send_signal(signal.SIGCONT)
        more_rewards(20)
        answer = _call(client, end)
        spin(until=lambda: diagnostics and diagnostics[-1]['demo_path'] == str(other) and
             diagnostics[-1]['demo_status'] == 'ready')
    finally:
        for cam in cameras:
            if cam.poll() is None:
                cam.send_signal(signal.SIGCONT)
                cam.terminate()
                cam.wait(timeout=10)
        node.terminate()
        node.wait(timeout=20)
        for s in subs:
            client.destroy_subscription(s)
        for c in (start, end, params):
            client.destroy_client(c)
    assert answer.success, answer.message
    text = open(log.name).read()
    frames = int(answer.message.split(' over ')[1].split(' ')[0])
    spin(0.5)
    assert frames == len(rewards), (answer.message, len(rewards))
    assert 'the camera paused 2 time(s)' in answer.message, answer.message
    longest = float(answer.message.split('the longest ')[1].split(' s)')[0])
    assert longest >= 5.0, answer.message
    last = diagnostics[-1]
    assert last['camera_pauses'] == '2' and last['demo_loads'] == '2' and last['frames_processed'] == str(frames)
    assert last['frames_rejected'] == '0' and last['episode_active'] == 'False', last
    assert 'demo_path changed; applied when the running episode ends' in text, text
    assert text.count('came again after') == 2 and 'in the running episode; it goes on when frames come again' in text
