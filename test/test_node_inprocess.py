"""The node in-process (private rclpy Context), driven as a ROS user drives it.

The ``ros2`` CLI verbs are made here through the calls they make: ``ros2 service call`` is a Trigger
call, ``ros2 param set/dump/load/describe`` are calls of the node's rcl_interfaces parameter services,
``ros2 topic echo --once`` is a subscriber that joins late. Every bad call answers success=false with
a message, and the node keeps running.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from conftest import BAGS, ROOT
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import (DescribeParameters, GetParameters, ListParameters, SetParameters,
                                SetParametersAtomically)
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosmsgs import camera_info, image
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from p2r_ros.config import ALL_SPECS, NOW
from p2r_ros.io.bag import read_frames
from p2r_ros.node import RewardNode

CAMERA = {'color/image_raw': '/camera/color/image_raw', 'depth/image_raw': '/camera/depth/image_raw',
          'color/camera_info': '/camera/color/camera_info', 'agent_mask': '/camera/agent_mask'}
REMAPS = [x for a, b in CAMERA.items() for x in ('-r', f'{a}:={b}')]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope='module')
def rollout():
    return read_frames(BAGS / 'drawer-open-v3' / 'rollout_000')[:12]


class Harness:
    """The node and a peer node (the user) in one executor; the peer's topics are the node's remapped ones."""

    def __init__(self, demo_path, *, namespace='', ros_args=(), **params):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, args=['test', '--ros-args', *REMAPS, *ros_args])
        overrides = [Parameter('demo_path', value=str(demo_path))] + [Parameter(k, value=v) for k, v in params.items()]
        self.node = RewardNode(context=self.ctx, parameter_overrides=overrides)
        self.peer = rclpy.create_node('peer', context=self.ctx, use_global_arguments=False)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.peer)
        self.pub_rgb = self.peer.create_publisher(Image, CAMERA['color/image_raw'], 10)
        self.pub_depth = self.peer.create_publisher(Image, CAMERA['depth/image_raw'], 10)
        self.pub_mask = self.peer.create_publisher(Image, CAMERA['agent_mask'], 10)
        self.pub_info = self.peer.create_publisher(CameraInfo, CAMERA['color/camera_info'], 10)
        self.ns = self.node.get_fully_qualified_name()
        self.rewards = []
        self.peer.create_subscription(Float32, f'{self.ns}/reward', lambda m: self.rewards.append(m.data), 100)
        self.start = self.peer.create_client(Trigger, f'{self.ns}/start_episode')
        self.end = self.peer.create_client(Trigger, f'{self.ns}/end_episode')
        self.spin_until(lambda: self.start.service_is_ready() and self.end.service_is_ready())
        self.spin_until(lambda: self.node.pipeline.demo_status != 'loading', timeout=120)
        # A demo whose objects the start finds in the depth (object_placement) makes the node subscribe to depth on
        # its next tick: frames sent before that subscription matches would not pair.
        pubs = {'depth': self.pub_depth, 'mask': self.pub_mask}
        self.spin_until(lambda: all(pubs[r].get_subscription_count() > 0 for r in self.node.pipeline._pairer.needs
                                    if self.node.pipeline.subscribed(r) == pubs[r].topic_name))

    def spin_until(self, cond, timeout=60.0):
        deadline = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < deadline, 'timed out'
            self.ex.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.02)

    def call(self, client, request=None):
        fut = client.call_async(request if request is not None else client.srv_type.Request())
        self.spin_until(fut.done)
        return fut.result()

    def service(self, srv_type, name, **fields):
        client = self.peer.create_client(srv_type, f'{self.ns}/{name}')
        assert client.wait_for_service(timeout_sec=30)
        try:
            return self.call(client, srv_type.Request(**fields))
        finally:
            self.peer.destroy_client(client)

    def param_set(self, **values):
        """``ros2 param set`` (one call per name, as the CLI makes it)."""
        params = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return self.service(SetParameters, 'set_parameters', parameters=params).results

    def send(self, frame, *, info=True, depth=True, rgb_encoding='rgb8', stamp=None):
        stamp = frame.stamp_ns if stamp is None else stamp
        h, w = frame.rgb.shape[:2]
        if info:
            self.pub_info.publish(camera_info(frame.K, h, w, stamp))
        rgb = frame.rgb if rgb_encoding == 'rgb8' else frame.depth
        self.pub_rgb.publish(image(rgb, rgb_encoding, stamp, frame.camera_frame))  # the bag's camera
        if depth:
            self.pub_depth.publish(image(frame.depth, '32FC1', stamp, frame.camera_frame))

    def wait_paired(self, n):
        self.spin_until(lambda: self.node.pipeline.counters.frames_paired >= n)

    def close(self):
        self.node.destroy_node()
        self.peer.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def harness(demo_npz):
    """The node scoring an RGB-D camera in 3-D (``point_dims: auto``): the depth path most tests exercise."""
    h = Harness(demo_npz, point_dims='auto')
    yield h
    h.close()


def _play(h, frames):
    h.send(frames[0])
    h.wait_paired(1)
    r = h.call(h.start)
    assert r.success, r.message
    for f in frames[1:]:
        h.send(f)
        h.spin_for(0.03)
    h.spin_until(lambda: len(h.rewards) >= len(frames))


def test_episode_publishes_one_reward_per_frame_and_a_latched_return(harness, rollout):
    h = harness
    _play(h, rollout)
    r = h.call(h.end)
    assert r.success and 'over 12 frames' in r.message, r.message
    late = []  # ``ros2 topic echo --once`` a moment after the end
    h.peer.create_subscription(Float32, f'{h.ns}/episode_return', lambda m: late.append(m.data), LATCHED)
    h.spin_until(lambda: late)
    assert late[0] == pytest.approx(np.mean(h.rewards), abs=1e-6)


def test_end_without_start(harness):
    r = harness.call(harness.end)
    assert not r.success and r.message == 'no episode is running; call ~/start_episode first'


def test_start_before_any_frame_arms_and_names_the_resolved_topics(harness, rollout):
    h = harness
    r = h.call(h.start)
    assert r.success and r.message.startswith(
        'episode armed: no frame received yet on /camera/color/image_raw (with /camera/depth/image_raw); '
        'it starts on the next frame'), r.message
    _next = [f for f in rollout[:3]]
    for f in _next:
        h.send(f)
        h.spin_for(0.05)
    h.spin_until(lambda: len(h.rewards) == 3)  # the armed start took the first frame
    assert h.call(h.end).message.endswith('over 3 frames')


def test_a_typed_start_during_a_hold_arms_for_the_next_frame(demo_npz, rollout):
    """``p2r-play --hold-first`` and a ``ros2 service call`` that takes longer than max_frame_age_s."""
    h = Harness(demo_npz, max_frame_age_s=0.2)
    try:
        h.send(rollout[0])
        h.wait_paired(1)
        h.spin_for(0.4)
        r = h.call(h.start)
        assert r.success and 'arrived 0.' in r.message and 'more than max_frame_age_s = 0.2 s' in r.message
        for f in rollout[1:4]:
            h.send(f)
            h.spin_for(0.05)
        h.spin_until(lambda: len(h.rewards) == 3)
        assert h.call(h.end).success
    finally:
        h.close()


def test_start_twice(harness, rollout):
    harness.send(rollout[0])
    harness.wait_paired(1)
    assert harness.call(harness.start).success
    r = harness.call(harness.start)
    assert not r.success and 'already running' in r.message
    assert harness.call(harness.end).success


def test_start_after_an_end_with_frames_arriving(harness, rollout):
    h = harness
    _play(h, rollout[:3])
    assert h.call(h.end).success
    r = h.call(h.start)
    assert 'no frame on /camera/color/image_raw since the last episode ended' in r.message
    assert not h.call(h.end).success  # cancels the armed start
    h.send(rollout[3])
    h.wait_paired(4)
    assert h.call(h.start).message.startswith('episode started on the frame stamped'), 'frames arrive: start at once'
    assert h.call(h.end).success


def test_frames_without_camera_info_are_named(harness, rollout):
    harness.send(rollout[0], info=False)
    harness.spin_for(0.8)  # longer than sync_timeout_s
    r = harness.call(harness.start)
    assert r.success and 'images arrive on /camera/color/image_raw but none was paired' in r.message
    assert '1 no camera info' in r.message, r.message


@pytest.mark.parametrize('params', [{'use_depth': False}, {'object_placement': False, 'object_tracker': 'none'}],
                         ids=['use_depth-false', 'no-object-placement-or-tracker'])
def test_2d_scores_the_colour_stream_alone(demo_npz, rollout, params):
    """2-D points (the default) without object_placement and the object tracker, or with use_depth off: neither
    depth nor agent_mask is subscribed, and a colour camera alone starts episodes."""
    h = Harness(demo_npz, **params)
    try:
        h.spin_for(0.2)
        assert h.peer.count_subscribers(CAMERA['agent_mask']) == 0
        assert h.peer.count_subscribers(CAMERA['depth/image_raw']) == 0
        h.send(rollout[0], info=False, depth=False)
        h.wait_paired(1)
        r = h.call(h.start)
        assert r.success and '2-D' in r.message, r.message
        assert h.call(h.end).success
    finally:
        h.close()


def test_the_defaults_pair_depth_in_2d_for_object_placement_and_say_so_without_it(demo_npz, rollout):
    """The defaults (2-D points, object_tracker icp, object_placement) on an RGB-D camera's topics: once the demo,
    whose points know their objects, has loaded, depth is subscribed and paired, and episodes start. A colour image
    without depth is not paired, and the start says why and what to set for a colour camera alone."""
    h = Harness(demo_npz)
    try:
        h.spin_until(lambda: h.peer.count_subscribers(CAMERA['depth/image_raw']) == 1)
        assert h.peer.count_subscribers(CAMERA['agent_mask']) == 0
        h.send(rollout[0], info=False, depth=False)
        h.spin_for(0.8)  # longer than sync_timeout_s
        r = h.call(h.start)
        assert r.success and 'none was paired' in r.message, r.message
        assert 'the demo knows its objects, for object_tracker icp and object_placement' in r.message, r.message
        assert r.message.count('set use_depth: false') == 1, r.message  # said once, by the hint or the last problem
        h.send(rollout[1])
        h.wait_paired(1)
        assert h.call(h.end).success  # the armed start took the paired frame
        assert len(h.rewards) >= 1
    finally:
        h.close()


def test_an_rgbd_camera_without_a_mask_topic(harness, rollout):
    """A plain RGB-D camera scored in 3-D: agent_mask is not subscribed, and episodes start."""
    h = harness
    h.spin_for(0.2)
    assert h.peer.count_subscribers(CAMERA['agent_mask']) == 0
    assert h.peer.count_subscribers(CAMERA['depth/image_raw']) == 1
    _play(h, rollout[:3])
    assert h.call(h.end).success
    assert all(res.successful for res in h.param_set(agent_occlusion=True))  # the one user of a rollout mask
    h.spin_until(lambda: h.peer.count_subscribers(CAMERA['agent_mask']) == 1)


def test_wrong_colour_encoding(harness, rollout):
    harness.send(rollout[0], rgb_encoding='32FC1')
    harness.wait_paired(1)
    r = harness.call(harness.start)
    assert not r.success and "/camera/color/image_raw has encoding '32FC1', expected one of rgb8" in r.message


def test_nan_depth(harness, rollout):
    f = rollout[0]
    bad = type(f)(rgb=f.rgb, depth=np.full_like(f.depth, np.nan), K=f.K, agent_mask=f.agent_mask, stamp_ns=f.stamp_ns)
    harness.send(bad)
    harness.wait_paired(1)
    r = harness.call(harness.start)
    assert not r.success and 'depth has no valid value' in r.message


def test_frame_size_change_mid_episode(harness, rollout):
    h = harness
    h.send(rollout[0])
    h.wait_paired(1)
    assert h.call(h.start).success
    f = rollout[1]
    small = type(f)(rgb=np.ascontiguousarray(f.rgb[:64, :64]), depth=np.ascontiguousarray(f.depth[:64, :64]),
                    K=f.K, agent_mask=None, stamp_ns=f.stamp_ns)
    h.send(small)
    h.send(rollout[2])
    h.spin_until(lambda: len(h.rewards) == 2 and h.node.pipeline.counters.rejected['frame'] == 1)
    r = h.call(h.end)
    assert r.success and '1 frame(s) were rejected' in r.message and 'frame size changed' in r.message


def test_param_set_takes_effect(harness, rollout):
    """``ros2 param set /p2r_reward max_frame_age_s 3600.0``: the next start honours it."""
    h = harness
    h.send(rollout[0])
    h.wait_paired(1)
    h.spin_for(1.2)  # older than the default max_frame_age_s
    [res] = h.param_set(max_frame_age_s=3600.0)
    assert res.successful
    assert h.call(h.start).message.startswith('episode started on the frame stamped 1.000 s')
    assert h.call(h.end).success


def test_debug_image_switches_on_at_once(harness, rollout):
    h = harness
    got = []
    h.peer.create_subscription(Image, f'{h.ns}/debug_image', got.append, 10)
    [res] = h.param_set(publish_debug_image=True)
    assert res.successful
    _play(h, rollout[:3])
    h.spin_until(lambda: len(got) == 3)
    assert (got[0].width, got[0].height, got[0].encoding) == (128, 128, 'rgb8')
    assert h.call(h.end).success


def test_param_set_during_an_episode_applies_at_the_next(harness, rollout):
    h = harness
    _play(h, rollout[:2])
    loads = h.node.pipeline.counters.demo_loads
    [res] = h.param_set(grid_size=20)
    assert res.successful
    [bad] = h.param_set(grid_size=1)
    assert not bad.successful and 'grid_size' in bad.reason
    h.spin_for(0.2)
    assert h.node.pipeline.counters.demo_loads == loads and h.node.pipeline.episode_state == 'running'
    assert h.call(h.end).success
    h.spin_until(lambda: h.node.pipeline.counters.demo_loads == loads + 1)


def test_param_set_of_a_bad_demo_path_is_refused_and_the_demo_stays(harness, rollout, tmp_path):
    h = harness
    [res] = h.param_set(demo_path=str(tmp_path / 'nonexistent.npz'))
    assert not res.successful and 'does not exist' in res.reason
    h.send(rollout[0])
    h.wait_paired(1)
    assert h.call(h.start).success


def test_describe_dump_and_load(harness):
    """``ros2 param describe``, then ``ros2 param load`` of the node's own ``ros2 param dump``: every
    p2r_ros parameter succeeds and no demo reloads; a load that changes several reloads it once."""
    h = harness
    names = list(ALL_SPECS)
    described = h.service(DescribeParameters, 'describe_parameters', names=names).descriptors
    for d in described:
        assert d.description and not d.read_only, d.name
        assert ('takes effect at the next episode' in d.description) == (ALL_SPECS[d.name].applies != NOW), d.name
    listed = h.service(ListParameters, 'list_parameters').result.names
    assert set(names) <= set(listed)
    ours = [n for n in listed if n in ALL_SPECS or n == 'use_sim_time']
    values = h.service(GetParameters, 'get_parameters', names=ours).values
    dump = {n: parameter_value_to_python(v) for n, v in zip(ours, values)}
    loads = h.node.pipeline.counters.demo_loads
    results = h.param_set(**dump)
    assert [r.reason for r in results if not r.successful] == []
    changed = dict(dump, grid_size=20, lk_levels=3, min_motion_px=3.0, sync_timeout_s=0.4)
    assert all(r.successful for r in h.param_set(**changed))
    h.spin_for(0.3)
    assert h.node.pipeline.counters.demo_loads == loads + 1
    assert described[names.index('tracker')].additional_constraints == 'one of: lk, cotracker, ptrack'
    assert described[names.index('grid_size')].integer_range[0].to_value == 100
    assert described[names.index('sync_tolerance_s')].type == ParameterType.PARAMETER_DOUBLE


def test_set_parameters_atomically(harness, tmp_path):
    """All or nothing: one bad value refuses the whole set; a good set reloads the demo once."""
    h = harness
    msgs = lambda **kw: [Parameter(k, value=v).to_parameter_msg() for k, v in kw.items()]  # noqa: E731
    loads = h.node.pipeline.counters.demo_loads
    res = h.service(SetParametersAtomically, 'set_parameters_atomically',
                    parameters=msgs(grid_size=20, demo_path=str(tmp_path / 'missing.npz'))).result
    assert not res.successful and 'does not exist' in res.reason
    assert h.node.get_parameter('grid_size').value == 32
    res = h.service(SetParametersAtomically, 'set_parameters_atomically',
                    parameters=msgs(grid_size=20, lk_levels=3, max_frame_age_s=2.0)).result
    assert res.successful
    h.spin_for(0.3)
    assert h.node.pipeline.counters.demo_loads == loads + 1 and h.node.get_parameter('grid_size').value == 20


def test_shipped_config_applies_under_a_namespace(demo_npz, tmp_path):
    """``--params-file config/p2r_reward.yaml -r __ns:=/robot1``: the file is keyed ``/**``."""
    text = (ROOT / 'config' / 'p2r_reward.yaml').read_text().replace('    grid_size: 32', '    grid_size: 24')
    params = tmp_path / 'p2r_reward.yaml'
    params.write_text(text)
    h = Harness(demo_npz, ros_args=('--params-file', str(params), '-r', '__ns:=/robot1'))
    try:
        assert h.ns == '/robot1/p2r_reward'
        assert h.node.get_parameter('grid_size').value == 24
    finally:
        h.close()


def test_qos_of_the_publications(harness):
    from p2r_ros.node import QOS

    h = harness
    for name in ('~/reward', '~/episode_return', '/diagnostics'):
        topic = name.replace('~', h.ns)
        found = []
        for _ in range(100):  # discovery takes longer on a loaded machine
            h.spin_for(0.05)
            found = [i for i in h.peer.get_publishers_info_by_topic(topic) if i.node_name == 'p2r_reward']
            if found:
                break
        [info] = found
        assert info.qos_profile.durability == QOS[name].durability, name
        assert info.qos_profile.reliability == QOS[name].reliability, name
    assert QOS['~/episode_return'].depth == 1 and QOS['~/episode_return'].durability == DurabilityPolicy.TRANSIENT_LOCAL


@pytest.mark.slow
def test_demo_from_bag_loads_in_background():
    h = Harness(BAGS / 'drawer-open-v3' / 'demo_00')
    try:
        assert h.node.pipeline.demo_status == 'ready', h.node.pipeline.demo_error
    finally:
        h.close()


def test_a_burst_of_400_requests_is_answered(harness):
    h = harness
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)  # the caller keeps its 400 answers
    clients = [h.peer.create_client(Trigger, f'{h.ns}/{name}', qos_profile=qos) for name in ('start_episode', 'end_episode')]
    for c in clients:
        assert c.wait_for_service(timeout_sec=5)
    futures = [clients[i % 2].call_async(Trigger.Request()) for i in range(400)]  # all sent before any is served
    h.spin_until(lambda: all(f.done() for f in futures), timeout=60)
    answers = [f.result() for f in futures]
    assert answers[0].message.startswith('episode armed') and answers[1].message.startswith('no episode was running')
    assert len({(a.success, a.message[:20]) for a in answers}) == 2  # the same two answers, alternately


def test_a_latched_camera_pose_published_before_the_node_starts_reaches_it(demo_npz, rollout):
    """The pose on ``camera_pose`` (a TransformStamped, as a calibration node latches it) is taken even when it was
    published before the node came up; a pose that is not a rotation is refused and the last one stays."""
    from geometry_msgs.msg import TransformStamped

    from p2r_ros.cli.play import _pose_message

    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['test'])
    calib = rclpy.create_node('calibration', context=ctx)
    pub = calib.create_publisher(TransformStamped, '/camera/camera_pose', LATCHED)
    pub.publish(_pose_message('world', 'corner3_optical_frame', rollout[0].camera_pose, 0))
    h = Harness(demo_npz, ros_args=('-r', 'camera_pose:=/camera/camera_pose'))  # another context: another process
    try:
        h.spin_until(lambda: h.node.pipeline._camera_pose is not None)
        np.testing.assert_allclose(h.node.pipeline._camera_pose, rollout[0].camera_pose, atol=1e-9)
        bad = _pose_message('world', 'corner3_optical_frame', rollout[0].camera_pose, 0)
        bad.transform.rotation.w = bad.transform.rotation.x = bad.transform.rotation.y = bad.transform.rotation.z = 0.0
        pub.publish(bad)
        h.spin_until(lambda: h.node.pipeline.counters.rejected['camera_pose'] == 1)
        np.testing.assert_allclose(h.node.pipeline._camera_pose, rollout[0].camera_pose, atol=1e-9)
    finally:
        calib.destroy_node()
        h.close()
        rclpy.try_shutdown(context=ctx)


def test_a_compressed_camera_is_scored_like_its_raw_twin(demo_npz, rollout):
    """jpeg colour on .../compressed and compressedDepth 16UC1 on .../compressedDepth, as a RealSense driver
    publishes them: the same number of rewards as the raw stream, each near the raw one."""
    from rosmsgs import compressed
    from sensor_msgs.msg import CompressedImage

    from p2r_ros.io.images import compressed_depth_message
    from p2r_ros.io.transcode import jpeg_message

    raw = Harness(demo_npz, point_dims='auto')
    try:
        _play(raw, rollout)
        want = list(raw.rewards)
    finally:
        raw.close()
    h = Harness(demo_npz, point_dims='auto', color_transport='compressed', depth_transport='compressedDepth')
    try:
        pub_rgb = h.peer.create_publisher(CompressedImage, CAMERA['color/image_raw'] + '/compressed', 10)
        pub_depth = h.peer.create_publisher(CompressedImage, CAMERA['depth/image_raw'] + '/compressedDepth', 10)
        r = h.call(h.start)
        assert 'no frame received yet on /camera/color/image_raw/compressed' in r.message, r.message
        for i, f in enumerate(rollout):
            h.pub_info.publish(camera_info(f.K, *f.rgb.shape[:2], f.stamp_ns))
            pub_rgb.publish(compressed(*jpeg_message(f.rgb, 95), f.stamp_ns, f.camera_frame))
            pub_depth.publish(compressed(*compressed_depth_message(f.depth), f.stamp_ns, f.camera_frame))
            h.spin_until(lambda: len(h.rewards) >= i + 1)
        got = np.array(h.rewards)
        assert len(got) == len(want) == len(rollout)
        assert np.abs(got - np.array(want)).max() <= 0.01, (got, want)
        diag = h.node.pipeline.diagnostics().values
        assert diag['subscribed'] == '/camera/color/image_raw/compressed /camera/depth/image_raw/compressedDepth'
    finally:
        h.close()


def test_a_camera_that_publishes_only_compressed_is_named_with_what_to_set(demo_npz, rollout):
    from rosmsgs import compressed
    from sensor_msgs.msg import CompressedImage

    from p2r_ros.io.transcode import jpeg_message

    h = Harness(demo_npz, point_dims='2d', use_depth=False)  # a colour camera alone
    try:
        pub = h.peer.create_publisher(CompressedImage, CAMERA['color/image_raw'] + '/compressed', 10)
        f = rollout[0]
        hint = 'a CompressedImage publisher is on /camera/color/image_raw/compressed; set color_transport: compressed'
        h.spin_until(lambda: hint in h.node.pipeline.diagnostics().values['transport_hint'])
        pub.publish(compressed(*jpeg_message(f.rgb), f.stamp_ns))
        r = h.call(h.start)
        assert r.success and 'no frame received yet on /camera/color/image_raw' in r.message and hint in r.message, \
            r.message
        assert h.node.pipeline.counters.frames_in == 0
        assert all(x.successful for x in h.param_set(color_transport='compressed'))
        h.spin_for(0.2)  # the node subscribes on its next tick
        for g in rollout[1:4]:
            pub.publish(compressed(*jpeg_message(g.rgb), g.stamp_ns))
            h.spin_for(0.05)
        h.spin_until(lambda: len(h.rewards) >= 1)
    finally:
        h.close()


def test_a_camera_preset_subscribes_to_the_drivers_topics(demo_npz, rollout):
    """``camera: realsense``: the node reads realsense2_camera's topics (aligned depth), whatever the remaps say."""
    from p2r_ros.io.presets import CAMERA_PRESETS

    rs = CAMERA_PRESETS['realsense'].topics
    h = Harness(demo_npz, point_dims='auto', camera='realsense')
    try:
        assert h.node.pipeline.diagnostics().values['subscribed'] == f'{rs.color} {rs.depth}'
        pubs = {'rgb': h.peer.create_publisher(Image, rs.color, 10), 'depth': h.peer.create_publisher(Image, rs.depth, 10),
                'info': h.peer.create_publisher(CameraInfo, rs.camera_info, 10)}
        for i, f in enumerate(rollout[:4]):
            pubs['info'].publish(camera_info(f.K, *f.rgb.shape[:2], f.stamp_ns))
            pubs['rgb'].publish(image(f.rgb, 'rgb8', f.stamp_ns, f.camera_frame))
            pubs['depth'].publish(image(f.depth, '16UC1', f.stamp_ns, f.camera_frame))
            if i == 0:
                h.wait_paired(1)
                assert h.call(h.start).success
            h.spin_until(lambda: len(h.rewards) >= i + 1)
        # Depth in the depth camera's own frame (realsense2_camera without align_depth) is refused, named.
        f = rollout[4]
        pubs['rgb'].publish(image(f.rgb, 'rgb8', f.stamp_ns, f.camera_frame))
        pubs['depth'].publish(image(f.depth, '16UC1', f.stamp_ns, 'camera_depth_optical_frame'))
        h.spin_until(lambda: 'aligned_depth_to_color' in h.node.pipeline.diagnostics().values['last_problem'])
    finally:
        h.close()
