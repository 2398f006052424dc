"""The node in-process (private rclpy Context): every bad call answers success=false with a message."""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from conftest import BAGS
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rosmsgs import camera_info, image
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from p2r_ros.config import scorer_config
from p2r_ros.core.demo import save_demo
from p2r_ros.io.bag import read_frames
from p2r_ros.io.demo_source import load_demo
from p2r_ros.node import RewardNode


@pytest.fixture(scope='module')
def demo_npz(tmp_path_factory):
    path = tmp_path_factory.mktemp('demo') / 'demo.npz'
    save_demo(load_demo(BAGS / 'drawer-open-v3' / 'demo_00', scorer_config()), path)
    return path


@pytest.fixture(scope='module')
def rollout():
    return read_frames(BAGS / 'drawer-open-v3' / 'rollout_000')[:12]


class Harness:
    def __init__(self, demo_path, **params):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        overrides = [Parameter('demo_path', value=str(demo_path))]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = RewardNode(context=self.ctx, parameter_overrides=overrides)
        self.peer = rclpy.create_node('peer', context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.peer)
        self.pub_rgb = self.peer.create_publisher(Image, 'color/image_raw', 10)
        self.pub_depth = self.peer.create_publisher(Image, 'depth/image_raw', 10)
        self.pub_mask = self.peer.create_publisher(Image, 'agent_mask', 10)
        self.pub_info = self.peer.create_publisher(CameraInfo, 'color/camera_info', 10)
        self.rewards, self.returns = [], []
        self.peer.create_subscription(Float32, '/p2r_reward/reward', lambda m: self.rewards.append(m.data), 100)
        self.peer.create_subscription(Float32, '/p2r_reward/episode_return', lambda m: self.returns.append(m.data), 10)
        self.start = self.peer.create_client(Trigger, '/p2r_reward/start_episode')
        self.end = self.peer.create_client(Trigger, '/p2r_reward/end_episode')
        self.spin_until(lambda: self.start.service_is_ready() and self.end.service_is_ready())
        self.spin_until(lambda: self.node.demo_status != 'loading', timeout=20)

    def spin_until(self, cond, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < deadline, 'timed out'
            self.ex.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.02)

    def call(self, client):
        fut = client.call_async(Trigger.Request())
        self.spin_until(fut.done)
        return fut.result()

    def send(self, frame, *, info=True, depth=True, mask=True, rgb_encoding='rgb8', stamp=None):
        stamp = frame.stamp_ns if stamp is None else stamp
        h, w = frame.rgb.shape[:2]
        if info:
            self.pub_info.publish(camera_info(frame.K, h, w, stamp))
        rgb = frame.rgb if rgb_encoding == 'rgb8' else frame.depth
        self.pub_rgb.publish(image(rgb, rgb_encoding, stamp))
        if depth:
            self.pub_depth.publish(image(frame.depth, '32FC1', stamp))
        if mask:
            self.pub_mask.publish(image(frame.agent_mask, 'mono8', stamp))

    def wait_frames(self, n):
        self.spin_until(lambda: self.node.counters['frames_in'] >= n and self.node._latest is not None
                        and not self.node._queue)

    def close(self):
        self.node.destroy_node()
        self.peer.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def harness(demo_npz):
    h = Harness(demo_npz)
    yield h
    h.close()


def test_episode_publishes_one_reward_per_frame(harness, rollout):
    h = harness
    h.send(rollout[0])
    h.wait_frames(1)
    r = h.call(h.start)
    assert r.success, r.message
    for f in rollout[1:]:
        h.send(f)
        h.spin_for(0.03)
    h.wait_frames(len(rollout))
    r = h.call(h.end)
    assert r.success and 'over 12 frames' in r.message, r.message
    h.spin_until(lambda: len(h.returns) == 1 and len(h.rewards) == 12)
    assert h.returns[0] == pytest.approx(np.mean(h.rewards), abs=1e-6)


def test_end_without_start(harness):
    r = harness.call(harness.end)
    assert not r.success and r.message == 'no episode is running; call ~/start_episode first'


def test_start_before_any_frame(harness):
    r = harness.call(harness.start)
    assert not r.success and r.message.startswith('no camera frame received yet on color/image_raw')


def test_start_twice(harness, rollout):
    harness.send(rollout[0])
    harness.wait_frames(1)
    assert harness.call(harness.start).success
    r = harness.call(harness.start)
    assert not r.success and 'already running' in r.message
    assert harness.call(harness.end).success


def test_start_before_camera_info(harness, rollout):
    harness.send(rollout[0], info=False)
    harness.wait_frames(1)
    r = harness.call(harness.start)
    assert not r.success and 'no camera_info has been received on color/camera_info' in r.message


def test_2d_starts_without_camera_info(demo_npz, rollout):
    h = Harness(demo_npz, point_dims='2d')  # 2-D points do not lift with depth: no intrinsics needed
    try:
        h.send(rollout[0], info=False)
        h.wait_frames(1)
        r = h.call(h.start)
        assert r.success and '2-D' in r.message, r.message
        assert h.call(h.end).success
    finally:
        h.close()


def test_wrong_colour_encoding(harness, rollout):
    harness.send(rollout[0], rgb_encoding='32FC1')
    harness.wait_frames(1)
    r = harness.call(harness.start)
    assert not r.success and "color/image_raw has encoding '32FC1', expected one of rgb8" in r.message


def test_nan_depth(harness, rollout):
    f = rollout[0]
    bad = type(f)(rgb=f.rgb, depth=np.full_like(f.depth, np.nan), K=f.K, agent_mask=f.agent_mask,
                  stamp_ns=f.stamp_ns)
    harness.send(bad)
    harness.wait_frames(1)
    r = harness.call(harness.start)
    assert not r.success and 'depth has no valid value' in r.message


def test_frame_size_change_mid_episode(harness, rollout):
    h = harness
    h.send(rollout[0])
    h.wait_frames(1)
    assert h.call(h.start).success
    f = rollout[1]
    small = type(f)(rgb=np.ascontiguousarray(f.rgb[:64, :64]), depth=np.ascontiguousarray(f.depth[:64, :64]),
                    K=f.K, agent_mask=np.ascontiguousarray(f.agent_mask[:64, :64]), stamp_ns=f.stamp_ns)
    h.send(small)
    h.send(rollout[2])
    h.wait_frames(3)
    r = h.call(h.end)
    assert r.success and '1 frame(s) were rejected' in r.message and 'frame size changed' in r.message
    assert h.node.counters['frames_rejected'] == 1
    h.spin_until(lambda: len(h.rewards) == 2)  # start frame + the good frame


def test_demo_change_refused_mid_episode(harness, rollout, demo_npz):
    h = harness
    h.send(rollout[0])
    h.wait_frames(1)
    assert h.call(h.start).success
    res = h.node.set_parameters([Parameter('demo_path', value=str(demo_npz))])
    assert not res[0].successful and 'episode is running' in res[0].reason
    res = h.node.set_parameters([Parameter('grid_size', value=1)])
    assert not res[0].successful and 'grid_size' in res[0].reason
    assert h.call(h.end).success


def test_demo_that_failed_to_load(tmp_path):
    h = Harness(tmp_path / 'missing.npz')
    try:
        assert h.node.demo_status == 'failed'
        r = h.call(h.start)
        assert not r.success and r.message.startswith('the demo failed to load: prepared demo')
        assert 'p2r-demo prepare' in r.message
    finally:
        h.close()


def test_demo_from_bag_loads_in_background():
    h = Harness(BAGS / 'drawer-open-v3' / 'demo_00')
    try:
        assert h.node.demo_status == 'ready', h.node.demo_error
    finally:
        h.close()
