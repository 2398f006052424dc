"""The live pipeline without ROS: pairing, queue, drops and rejections, the episode's states, parameters.

The worker is driven by hand (``threaded=False``: :meth:`process_queued`) and time by a fake clock, so
every count here is exact.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import BAGS

from p2r_ros.config import scorer_config
from p2r_ros.core import EpisodeScorer, load_demo_npz
from p2r_ros.errors import DemoError
from p2r_ros.io.bag import read_frames
from p2r_ros.live import LivePipeline

S = 1_000_000_000


class Clock:
    def __init__(self) -> None:
        self.ns = 1000 * S

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> None:
        self.ns += int(seconds * S)


class Sink:
    def __init__(self) -> None:
        self.rewards, self.returns, self.lines = [], [], []

    def reward(self, scored):
        self.rewards.append(scored)

    def episode_return(self, value):
        self.returns.append(value)

    def log(self, level, text):
        self.lines.append((level, text))


@pytest.fixture(scope='module')
def rollout():
    return read_frames(BAGS / 'drawer-open-v3' / 'rollout_000')


class Rig:
    """A pipeline fed an RGB-D camera and scoring in 3-D (``point_dims: auto``): the depth path is what
    most of these tests exercise (the default, 2-D, pairs depth only for object_placement)."""

    def __init__(self, demo_npz, **values):
        self.clock, self.sink = Clock(), Sink()
        self.p = LivePipeline({'demo_path': str(demo_npz), 'point_dims': 'auto', **values}, sink=self.sink,
                              clock=self.clock, threaded=False)
        assert self.p.wait_for_demo(), self.p.demo_error

    def send(self, frame, *, depth=True, info=True, stamp=None, rgb=None):
        stamp = frame.stamp_ns if stamp is None else stamp
        if info:
            self.p.camera_info(frame.K)
        if frame.camera_pose is not None:  # the bag's /tf_static, as a calibrated camera publishes it
            self.p.camera_pose(frame.camera_pose)
        self.p.push('color', frame.rgb if rgb is None else rgb, stamp)
        if depth:
            self.p.push('depth', frame.depth, stamp)

    def close(self):
        self.p.close()


@pytest.fixture
def rig(demo_npz):
    r = Rig(demo_npz)
    yield r
    r.close()


def test_rewards_equal_the_offline_scorer(rig, rollout):
    rig.send(rollout[0])
    assert rig.p.start_episode().message.startswith('episode started on the frame stamped 1.000 s')
    for f in rollout[1:]:
        rig.send(f)
        rig.p.process_queued()
    answer = rig.p.end_episode()
    assert answer.success and answer.message.endswith(f'over {len(rollout)} frames'), answer.message
    offline = EpisodeScorer(load_demo_npz(rig.p.values['demo_path']), scorer_config(point_dims='auto')).score(rollout)
    assert [s.reward for s in rig.sink.rewards] == list(offline.rewards)
    assert rig.sink.returns == [offline.episode_return]


def _live_in_2d_pairs_depth_and_scores_as_offline(demo_npz, rollout, **values):
    """A 2-D episode with ``values`` pairs depth and camera_info, and its rewards are the offline scorer's (returned)."""
    rig = Rig(demo_npz, point_dims='2d', **values)
    try:
        assert rig.p._pairer.needs == ('depth',) and rig.p._pairer.need_info
        rig.send(rollout[0])
        assert rig.p.start_episode().success
        for f in rollout[1:]:
            rig.send(f)
            rig.p.process_queued()
        assert rig.p.end_episode().success
        scorer = EpisodeScorer(load_demo_npz(rig.p.values['demo_path']), scorer_config(point_dims='2d', **values))
        assert scorer.demo.groups is not None
        offline = scorer.score(rollout)
        assert [s.reward for s in rig.sink.rewards] == list(offline.rewards)
        return offline
    finally:
        rig.close()


def test_the_object_tracker_reads_depth_in_2d_and_its_rewards_are_offlines(demo_npz, rollout):
    """With ``object_tracker: icp`` (the default) a 2-D episode still pairs depth and camera_info (the fit needs
    them), and the node's rewards are the offline scorer's; in 2-D without it and without object_placement nothing
    is paired with colour."""
    plain = Rig(demo_npz, point_dims='2d', object_placement=False, object_tracker='none')
    assert plain.p._pairer.needs == () and not plain.p._pairer.need_info
    plain.close()
    offline = _live_in_2d_pairs_depth_and_scores_as_offline(demo_npz, rollout, object_tracker='icp',
                                                            object_placement=False)
    plain_offline = EpisodeScorer(load_demo_npz(str(demo_npz)), scorer_config(
        point_dims='2d', object_placement=False, object_tracker='none')).score(rollout)
    assert list(offline.rewards) != list(plain_offline.rewards)  # the objects' points moved otherwise


def test_object_placement_pairs_depth_in_2d_once_the_demo_knows_its_objects_and_its_rewards_are_offlines(demo_npz,
                                                                                                         rollout):
    """With ``object_placement`` (the default) a 2-D episode pairs depth and camera_info once a demo whose points
    know their objects is loaded (the start finds them again in the depth), so live scores what offline scores."""
    offline = _live_in_2d_pairs_depth_and_scores_as_offline(demo_npz, rollout)
    plain_offline = EpisodeScorer(load_demo_npz(str(demo_npz)),
                                  scorer_config(point_dims='2d', object_placement=False)).score(rollout)
    assert list(offline.rewards) != list(plain_offline.rewards)  # the objects' points started elsewhere


def test_a_full_queue_drops_the_oldest_and_the_end_says_so(rig, rollout):
    rig.send(rollout[0])
    assert rig.p.start_episode().success
    for f in rollout[1:7]:  # six frames while the worker is busy: a queue of 4 drops two
        rig.send(f)
    assert rig.p.counters.dropped['queue_full'] == 2
    assert rig.p.process_queued() == 4
    answer = rig.p.end_episode()
    assert 'over 5 frames' in answer.message and '2 frame(s) were dropped (2 queue full)' in answer.message
    assert [s.stamp_ns for s in rig.sink.rewards] == [rollout[i].stamp_ns for i in (0, 3, 4, 5, 6)]


def test_queue_size_applies_at_once(rig, rollout):
    assert rig.p.check({'frame_queue_size': 1}) == ''
    assert rig.p.apply({'frame_queue_size': 1}) == []  # nothing to wait for
    rig.send(rollout[0])
    rig.p.start_episode()
    for f in rollout[1:4]:
        rig.send(f)
    assert rig.p.counters.dropped['queue_full'] == 2 and rig.p.process_queued() == 1


@pytest.mark.parametrize('reward,level,note', [
    ('goal_distance', 'info', 'the episode record keeps the last 10 of 25 rewards (max_episode_frames = 10); the return '
                              'covers all of them'),
    ('sinkhorn', 'warn', 'the sinkhorn reward of each frame after the first 10 saw only the last 10 frames '
                         '(max_episode_frames = 10; this episode has 25)')])
def test_a_long_episode_returns_the_mean_of_every_reward_and_says_what_the_limit_kept(demo_npz, rollout, reward,
                                                                                      level, note):
    r = Rig(demo_npz, max_episode_frames=10, reward=reward)
    r.send(rollout[0])
    r.p.start_episode()
    for f in rollout[1:25]:
        r.send(f)
        r.p.process_queued()
    diag = r.p.diagnostics()
    assert diag.values['episode_frames'] == '25' and diag.values['episode_limit'] == note
    assert diag.level == ('warn' if level == 'warn' else 'ok')  # warn only where the rewards themselves changed
    answer = r.p.end_episode()
    rewards = [s.reward for s in r.sink.rewards]
    assert len(rewards) == 25 and r.sink.returns[0] == pytest.approx(sum(rewards) / 25, rel=1e-12)
    assert answer.message.endswith(f'over 25 frames; {note}'), answer.message
    assert [lvl for lvl, text in r.sink.lines if 'longer than max_episode_frames' in text] == [level]
    r.close()


def test_colour_without_depth_is_dropped_by_cause(rig, rollout):
    for f in rollout[:3]:
        rig.send(f, depth=False)
    rig.p.push('depth', rollout[3].depth, rollout[3].stamp_ns)  # later: none within the tolerance for the three
    assert rig.p.counters.dropped['unpaired_depth'] == 3 and rig.p.counters.frames_paired == 0
    answer = rig.p.start_episode()
    assert answer.success and answer.message.startswith(
        'episode armed: images arrive on /camera/color/image_raw but none was paired (with /camera/depth/image_raw) '
        '(dropped so far: 3 unpaired depth)'), answer.message


def test_pairing_timeout_without_camera_info(rig, rollout):
    rig.send(rollout[0], info=False)
    rig.clock.advance(0.6)
    rig.p.tick()
    assert rig.p.counters.dropped['no_camera_info'] == 1


def test_undecodable_messages_are_rejected_and_named(rig, rollout):
    rig.p.push('color', b'\x07\x07\x00\x00garbage')
    assert rig.p.counters.rejected['message'] == 1
    answer = rig.p.start_episode()
    assert 'last problem: message dropped' in answer.message and '(0.0 s ago)' in answer.message
    assert rig.sink.lines[-1][0] == 'warn'


def test_a_frame_the_scorer_refuses_is_counted_and_named_at_the_end(rig, rollout):
    rig.send(rollout[0])
    rig.p.start_episode()
    small = rollout[1]
    rig.p.camera_info(small.K)
    rig.p.push('color', np.ascontiguousarray(small.rgb[:64, :64]), small.stamp_ns)
    rig.p.push('depth', np.ascontiguousarray(small.depth[:64, :64]), small.stamp_ns)
    rig.send(rollout[2])
    rig.p.process_queued()
    answer = rig.p.end_episode()
    assert '1 frame(s) were rejected (last: frame size changed from 128x128 to 64x64 px' in answer.message
    assert rig.p.counters.rejected['frame'] == 1 and len(rig.sink.rewards) == 2


def test_a_frame_stamped_before_the_first_is_rejected(rig, rollout):
    rig.send(rollout[1])
    rig.p.start_episode()
    old = rollout[0]  # a replay: depth first, or the pairer knows (from the newer depth) it has none
    rig.p.push('depth', old.depth, old.stamp_ns)
    rig.p.push('color', old.rgb, old.stamp_ns)
    rig.p.process_queued()
    assert rig.p.counters.rejected['stamp'] == 1
    assert 'was the camera clock reset?' in rig.p.end_episode().message


def test_a_replay_and_duplicates_within_an_episode_are_rejected_and_counted(rig, rollout):
    rig.send(rollout[0])
    rig.p.start_episode()
    for f in [*rollout[1:10], rollout[9], *rollout[:10], *rollout[10:15]]:  # a duplicate, a replay, then on
        rig.send(f)
        rig.p.process_queued()
    answer = rig.p.end_episode()
    assert rig.p.counters.rejected['stamp'] == 11 and len(rig.sink.rewards) == 15
    assert [s.stamp_ns for s in rig.sink.rewards] == [f.stamp_ns for f in rollout[:15]]
    assert 'over 15 frames; 11 frame(s) were rejected (last: frame stamped 1.337 s rejected: not later than the ' \
           'last one scored (1.337 s): a stream replayed or sent twice, or was the camera clock reset?' in answer.message
    assert rig.sink.returns[0] == pytest.approx(np.mean([s.reward for s in rig.sink.rewards]), rel=1e-12)


def test_colour_without_depth_mid_episode_is_warned_throttled_counted_and_aged(rig, rollout):
    rig.send(rollout[0])
    rig.p.start_episode()
    stamp = rollout[0].stamp_ns
    for i in range(1, 151):  # 5 s at 30 Hz; depth stops after the 10th frame and comes back at the 140th
        f = rollout[i % len(rollout)]
        rig.clock.advance(1 / 30)
        rig.send(f, stamp=stamp + i * 33_333_333, depth=i <= 10 or i >= 140)
        rig.p.tick()
        rig.p.process_queued()
    answer = rig.p.end_episode()
    assert answer.message.endswith('; 129 frame(s) were dropped (129 unpaired depth)'), answer.message
    assert len(rig.sink.rewards) == 151 - 129
    warned = [text for level, text in rig.sink.lines if level == 'warn']
    assert len(warned) == 2  # one every WARN_PERIOD_S (2 s) over the 3.8 s of drops
    assert warned[0].startswith('colour frames on /camera/color/image_raw are dropped: no depth on '
                                '/camera/depth/image_raw within sync_tolerance_s = 0.02 s of their stamps (1 so far); '
                                'check that /camera/depth/image_raw is published, or set point_dims 2d')
    assert warned[1].endswith('(62 so far); check that /camera/depth/image_raw is published, or set point_dims 2d '
                              '(and 60 more like it in the last 2.0 s)'), warned[1]
    rig.clock.advance(60)
    # The problem belonged to the episode that ended: the next start does not report it as its own (probe R9) ...
    assert 'last problem' not in rig.p.start_episode().message
    # ... and /diagnostics keeps it, with its age.
    assert rig.p.diagnostics().values['last_problem'].endswith(' s ago)')


def test_a_camera_pause_mid_episode_is_told_counted_and_the_episode_goes_on(rig, rollout):
    rig.send(rollout[0])
    rig.p.start_episode()
    for f in rollout[1:5]:
        rig.clock.advance(1 / 30)
        rig.send(f)
        rig.p.process_queued()
    rig.clock.advance(5.0)  # the camera stops for 5 s
    rig.p.tick()
    assert rig.sink.lines[-1] == ('warn', 'no frame on /camera/color/image_raw for 5.0 s in the running episode; it '
                                          'goes on when frames come again')
    assert rig.p.diagnostics().values['seconds_since_frame'] == '5.0'
    for f in rollout[5:10]:
        rig.send(f)
        rig.p.process_queued()
        rig.clock.advance(1 / 30)
    assert ('info', 'frames on /camera/color/image_raw came again after 5.0 s without any; the running episode goes '
                    'on') in rig.sink.lines
    assert rig.p.diagnostics().values['camera_pauses'] == '1'
    answer = rig.p.end_episode()
    assert answer.message.endswith('over 10 frames; the camera paused 1 time(s) (no frame for more than '
                                   'max_frame_age_s = 1 s; the longest 5.0 s)'), answer.message


def test_an_end_takes_the_queued_frame_that_starts_an_armed_episode_and_it_never_reaches_the_next(rig, rollout):
    rig.p.start_episode()  # armed
    rig.send(rollout[1])  # queued for the armed episode, not yet taken by the worker
    answer = rig.p.end_episode()  # the frame came before the end: it starts the episode, which then ends
    assert answer.success and answer.message.endswith('over 1 frames'), answer.message
    rig.send(rollout[2])
    assert rig.p.start_episode().message.startswith('episode started on the frame stamped 1.075 s')
    rig.send(rollout[3])
    assert rig.p.process_queued() == 1
    answer = rig.p.end_episode()
    assert answer.message.endswith('over 2 frames') and not rig.p.counters.rejected, answer.message


def test_quick_starts_and_ends_while_frames_arrive_on_another_thread_reject_nothing(demo_npz, rollout):
    import threading

    sink = Sink()
    p = LivePipeline({'demo_path': str(demo_npz), 'point_dims': 'auto'}, sink=sink)  # the worker thread too
    assert p.wait_for_demo()
    stop = threading.Event()

    def camera():
        i = 0
        while not stop.is_set():
            f = rollout[i % len(rollout)]
            p.camera_info(f.K)
            p.push('color', f.rgb, S + i * 10_000_000)
            p.push('depth', f.depth, S + i * 10_000_000)
            i += 1
            stop.wait(0.002)

    feeder = threading.Thread(target=camera)
    feeder.start()
    answers = []
    try:
        for _ in range(60):
            p.start_episode()
            answers.append(p.end_episode().message)
    finally:
        stop.set()
        feeder.join()
        p.close()
    assert not p.counters.rejected and not [a for a in answers if 'rejected' in a], answers


def test_start_before_any_frame_arms_and_the_next_frame_starts(rig, rollout):
    answer = rig.p.start_episode()
    assert answer.success and answer.message == (
        'episode armed: no frame received yet on /camera/color/image_raw (with /camera/depth/image_raw); it starts '
        'on the next frame, if one comes within start_timeout_s = 10 s')
    assert rig.p.episode_state == 'armed'
    assert 'already armed' in rig.p.start_episode().message
    rig.send(rollout[0])
    rig.p.process_queued()
    assert rig.p.episode_state == 'running' and len(rig.sink.rewards) == 1
    assert rig.sink.lines[-1][1].startswith('episode started on the frame stamped 1.000 s')


def test_a_stale_frame_arms_and_max_frame_age_applies_at_once(rig, rollout):
    rig.send(rollout[0])
    rig.clock.advance(1.8)
    answer = rig.p.start_episode()
    assert answer.success and 'the newest frame on /camera/color/image_raw (with /camera/depth/image_raw) arrived ' \
                              '1.8 s ago (more than max_frame_age_s = 1 s)' in answer.message
    rig.p.end_episode()  # cancels the armed episode
    rig.send(rollout[1])
    rig.clock.advance(1.8)
    rig.p.apply({'max_frame_age_s': 3600.0})
    assert rig.p.start_episode().message.startswith('episode started on the frame stamped')


def test_an_armed_episode_times_out_and_end_cancels_it(rig, rollout):
    rig.p.start_episode()
    rig.clock.advance(10.5)
    rig.p.tick()
    assert rig.p.episode_state == 'idle'
    assert rig.sink.lines[-1] == ('error', 'the armed episode was cancelled: no frame started it within '
                                           'start_timeout_s = 10 s (no frame received yet on /camera/color/image_raw '
                                           '(with /camera/depth/image_raw))')
    rig.p.start_episode()
    answer = rig.p.end_episode()
    assert not answer.success and answer.message.startswith('no episode was running: the armed one was cancelled')


def test_after_an_end_the_next_start_waits_for_a_new_frame(rig, rollout):
    rig.send(rollout[0])
    rig.p.start_episode()
    rig.send(rollout[1])
    rig.p.process_queued()
    assert rig.p.end_episode().success
    answer = rig.p.start_episode()
    assert answer.message.startswith('episode armed: no frame on /camera/color/image_raw since the last episode ended')
    rig.p.end_episode()
    rig.send(rollout[2])  # frames arriving: the start is immediate
    assert rig.p.start_episode().message.startswith('episode started on the frame stamped')


def test_a_rollout_of_another_size_is_scored_with_one_warning(rig, rollout):
    f = rollout[0]
    K = f.K.copy()
    K[:2] /= 4
    rig.p.camera_info(K)
    small = (f.rgb[::4, ::4].copy(), f.depth[::4, ::4].copy())
    rig.p.push('color', small[0], f.stamp_ns)
    rig.p.push('depth', small[1], f.stamp_ns)
    answer = rig.p.start_episode()
    assert answer.success and answer.message.count('warning:') == 1
    assert 'the rollout is 32x32 px and the demo 128x128 px' in answer.message
    assert [lvl for lvl, text in rig.sink.lines if '32x32' in text] == ['warn']


def test_same_values_and_bad_values(rig):
    for name, value in rig.p.values.items():
        assert rig.p.check({name: value}) == '', name
        assert rig.p.apply({name: value}) == []
    assert 'must be an integer' in rig.p.check({'grid_size': 'abc'})
    assert 'must be <= 100' in rig.p.check({'grid_size': 1000})
    assert 'must be one of lk, cotracker, ptrack' in rig.p.check({'tracker': 'bogus'})
    assert rig.p.check({'use_sim_time': True}) == ''  # not ours: left to rclpy


def test_depth_limits_out_of_order_are_refused_at_start_up_and_on_set(rig, demo_npz):
    from p2r_ros.errors import ConfigError

    says = "parameter 'min_depth_m' (20) must be below 'max_depth_m' (10)"
    assert rig.p.check({'min_depth_m': 20.0}).startswith(says)
    assert rig.p.check({'max_depth_m': 0.01}).startswith("parameter 'min_depth_m' (0.05) must be below 'max_depth_m'")
    assert rig.p.check({'min_depth_m': 20.0, 'max_depth_m': 50.0}) == ''  # together, in order
    with pytest.raises(ConfigError, match=r"'min_depth_m' \(20\) must be below"):
        LivePipeline({'demo_path': str(demo_npz), 'min_depth_m': 20.0}, sink=Sink(), threaded=False)


@pytest.mark.parametrize('k,says', [
    ([0.0] * 9, 'unusable K [0.0, 0.0, 0.0'),
    ([-100.0, 0, 64, 0, 100, 64, 0, 0, 1], 'unusable K [-100.0'),
    ([100.0, 0, 64], 'has no 3x3 K'),
])
def test_an_unusable_camera_info_is_named_as_received_but_unusable(rig, rollout, k, says):
    from types import SimpleNamespace

    for value in (SimpleNamespace(k=k), np.array(k, np.float64).reshape(-1, 3) if len(k) == 9 else None):
        if value is None:
            continue
        rig.p.camera_info(value)
        assert rig.sink.lines[-1][1].startswith('camera_info received but unusable: /camera/color/camera_info ')
        assert says in rig.sink.lines[-1][1]
    rig.send(rollout[0], info=False)
    rig.clock.advance(0.6)
    rig.p.tick()
    answer = rig.p.start_episode().message
    assert 'dropped so far: 1 no camera info' in answer and 'last problem: colour frames on /camera/color/image_raw ' \
           'are dropped: no usable camera_info on /camera/color/camera_info (the last one received was unusable)' \
           in answer, answer
    assert rig.p.counters.rejected['camera_info'] >= 1


def test_an_image_larger_than_max_image_pixels_is_refused_before_any_work(rig, rollout):
    from rclpy.serialization import serialize_message
    from rosmsgs import image

    rig.p.push('color', serialize_message(image(np.zeros((3000, 4000, 3), np.uint8), 'rgb8', rollout[0].stamp_ns)))
    assert rig.p.counters.rejected['size'] == 1 and rig.p.counters.frames_paired == 0
    assert rig.sink.lines[-1] == ('warn', 'an image of 4000x3000 px (12.0 megapixels) on /camera/color/image_raw is '
                                          'refused: more than max_image_pixels = 4000000; give the camera a lower '
                                          'resolution, or raise max_image_pixels')
    assert rig.p.check({'max_image_pixels': 128 * 128 - 1}) == ''
    rig.p.apply({'max_image_pixels': 128 * 128 - 1})  # applies at once
    rig.send(rollout[0])
    assert rig.p.counters.rejected['size'] == 3  # its colour and its depth
    rig.p.apply({'max_image_pixels': 128 * 128})
    rig.send(rollout[1])
    assert rig.p.start_episode().success


def test_a_bad_demo_path_is_refused_and_the_demo_stays(rig, rollout, tmp_path):
    reason = rig.p.check({'demo_path': str(tmp_path / 'nonexistent.npz')})
    assert 'prepared demo' in reason and 'does not exist' in reason
    assert 'demo_path cannot be emptied' in rig.p.check({'demo_path': ''})
    rig.send(rollout[0])
    assert rig.p.start_episode().success


def test_changes_during_an_episode_wait_for_its_end_and_reload_once(rig, rollout, demo_npz, tmp_path):
    other = tmp_path / 'other.npz'
    other.write_bytes(demo_npz.read_bytes())
    rig.send(rollout[0])
    rig.p.start_episode()
    loads = rig.p.counters.demo_loads
    for change in ({'grid_size': 20}, {'min_motion_px': 3.0}, {'demo_path': str(other)}, {'matcher': 'ncc'}):
        assert rig.p.check(change) == ''
        notes = rig.p.apply(change)
        assert notes and notes[0].endswith('applied when the running episode ends')
    rig.p.tick()
    assert rig.p.counters.demo_loads == loads and rig.p.episode_state == 'running'
    rig.p.end_episode()
    assert rig.p.wait_for_demo()
    assert rig.p.counters.demo_loads == loads + 1


def test_one_batch_of_changes_is_one_reload(rig, demo_npz, tmp_path):
    other = tmp_path / 'other.npz'
    other.write_bytes(demo_npz.read_bytes())
    loads = rig.p.counters.demo_loads
    for name, value in (('grid_size', 24), ('lk_levels', 3), ('demo_path', str(other))):
        rig.p.apply({name: value})
    rig.p.tick()
    assert rig.p.wait_for_demo() and rig.p.counters.demo_loads == loads + 1


def test_a_demo_that_fails_to_load_leaves_the_working_one(rig, rollout, tmp_path):
    from bagmaker import make_bag

    bag = make_bag(tmp_path / 'one_frame', n=1)  # passes the quick check; preparing it fails (one frame)
    assert rig.p.check({'demo_path': str(bag)}) == ''
    rig.p.apply({'demo_path': str(bag)})
    rig.p.tick()
    rig.p.wait_for_demo()
    assert rig.p.demo_status == 'ready' and rig.p.demo_error
    assert any(lvl == 'error' and 'the demo loaded before stays in use' in text for lvl, text in rig.sink.lines)
    assert rig.p.diagnostics().level == 'warn'
    rig.send(rollout[0])
    assert rig.p.start_episode().success


def test_a_prepared_demo_with_bad_arrays_is_refused_and_the_demo_stays(rig, rollout, demo_npz, tmp_path):
    data = dict(np.load(demo_npz))
    data['tracks_2d'] = data['tracks_2d'][:, 0, 0]  # 1-D: the loader thread died on it (IndexError)
    bad = tmp_path / 'flat.npz'
    np.savez(bad, **data)
    assert "'tracks_2d' has shape (51,), expected (H frames, n points, 2)" in rig.p.check({'demo_path': str(bad)})
    rig.p.apply({'demo_path': str(bad)})  # as if the file changed after the check: the load fails
    rig.p.tick()
    rig.p.wait_for_demo()
    assert rig.p.demo_status == 'ready' and "'tracks_2d' has shape (51,)" in rig.p.demo_error
    rig.send(rollout[0])
    assert rig.p.start_episode().success


def test_an_unexpected_error_while_loading_never_leaves_the_demo_loading(demo_npz):
    def broken(demo, config):
        raise IndexError('tuple index out of range')

    p = LivePipeline({'demo_path': str(demo_npz)}, sink=Sink(), threaded=False, scorer_factory=broken)
    assert not p.wait_for_demo() and p.demo_status == 'failed'
    assert p.start_episode().message == ('the demo failed to load: unexpected error (IndexError: tuple index out '
                                         'of range)')
    p.close()


def test_companions_follow_what_uses_them(demo_npz):
    auto = {'point_dims': 'auto'}
    for values, expected in (({}, ()), (auto, ('depth',)), ({**auto, 'agent_occlusion': True}, ('depth', 'mask')),
                             ({'agent_occlusion': True}, ('mask',)), ({**auto, 'use_depth': False}, ()),
                             ({**auto, 'agent_occlusion': True, 'tracker': 'cotracker'}, ('depth',))):
        p = LivePipeline({'demo_path': str(demo_npz), **values}, sink=Sink(), threaded=False)
        assert p.companions == expected, values
        p.close()
    r = Rig(demo_npz)
    r.p.apply({'agent_occlusion': True})
    assert r.p.companions == ('depth',)  # at the next pause between episodes
    r.p.tick()
    assert r.p.companions == ('depth', 'mask')
    r.close()


def test_bad_start_up_values_raise(demo_npz, tmp_path):
    from p2r_ros.errors import ConfigError

    with pytest.raises(ConfigError, match='tracker'):
        LivePipeline({'tracker': 'bogus'}, sink=Sink(), threaded=False)
    with pytest.raises(DemoError, match='does not exist'):
        LivePipeline({'demo_path': str(tmp_path / 'missing.npz')}, sink=Sink(), threaded=False)
    p = LivePipeline({}, sink=Sink(), threaded=False)
    assert p.start_episode().message == 'no demo: demo_path is empty; set it to a prepared .npz, a bag or a video'
    assert p.diagnostics().level == 'error'
    p.close()


def test_the_worker_thread_scores_what_is_queued(demo_npz, rollout):
    sink = Sink()
    p = LivePipeline({'demo_path': str(demo_npz)}, sink=sink)
    try:
        assert p.wait_for_demo()
        p.camera_info(rollout[0].K)
        for f in rollout[:10]:
            p.push('color', f.rgb, f.stamp_ns)
            p.push('depth', f.depth, f.stamp_ns)
            if f is rollout[0]:
                assert p.start_episode().success
        answer = p.end_episode()  # waits for the queued frames
        dropped = p.counters.dropped['queue_full']
        assert answer.message.startswith(f'episode return ') and f'over {10 - dropped} frames' in answer.message
        assert len(sink.rewards) == 10 - dropped
    finally:
        p.close()


def test_a_camera_pose_is_checked_and_an_unusable_one_leaves_the_last_in_use(demo_npz, rollout):
    from types import SimpleNamespace as NS

    rig = Rig(demo_npz, view_warp='always')  # the bundled cameras differ by 1.6 degrees: auto would not move the demo
    pose = rollout[0].camera_pose
    rig.p.camera_pose(pose)
    bad = NS(transform=NS(translation=NS(x=0.0, y=0.0, z=float('nan')), rotation=NS(x=0.0, y=0.0, z=0.0, w=1.0)),
             child_frame_id='camera_optical', header=NS(frame_id='world'))
    rig.p.camera_pose(bad)
    rig.p.camera_pose(np.diag([2.0, 1.0, 1.0, 1.0]))
    assert rig.p.counters.rejected['camera_pose'] == 2
    warned = [t for level, t in rig.sink.lines if level == 'warn']
    assert warned[0].startswith('camera pose received but unusable: a camera pose needs a finite translation')
    assert warned[0].endswith('the last usable pose stays in use')
    rig.send(rollout[0])
    assert rig.p.start_episode().success
    assert rig.p._scorer._views, 'the episode saw the demo from the rollout camera'
    assert np.array_equal(next(iter(rig.p._scorer._views.values())).camera_pose, pose)
    rig.close()


def test_the_colour_frame_id_tells_another_camera_and_its_matcher(demo_npz):
    """Without camera poses, a colour image whose header names another camera than the demo's is matched by the
    cross-view matcher (descriptors); the demo's own camera by sift. The start's answer says which."""
    from rclpy.serialization import serialize_message
    from rosmsgs import image

    rig = Rig(demo_npz, point_dims='2d', use_depth=False)  # colour alone: no depth, no camera_info, no pose
    for bag, says in ((BAGS / 'drawer-open-v3' / 'rollout_000', '(sift)'),
                      (BAGS / 'corner2' / 'drawer-open-v3' / 'rollout_000', '(descriptors)')):
        f = read_frames(bag)[0]
        rig.p.push('color', serialize_message(image(f.rgb, 'rgb8', f.stamp_ns, f.camera_frame)))
        answer = rig.p.start_episode()
        assert answer.success and says in answer.message, answer.message
        assert rig.p.end_episode().success
    rig.close()
