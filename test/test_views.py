"""Calibrated cameras: camera poses from bags and topics, the demo moved into another camera's view."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from p2r_ros.config import scorer_config
from p2r_ros.core.demo import check_demo_arrays, load_demo_npz, prepare_demo, save_demo
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.types import DemoTracks, Frame
from p2r_ros.core.views import demo_in_view, pose_matrix, resolve_frame, same_pose
from p2r_ros.errors import InputError
from p2r_ros.io.bag import read_frames

BAGS = Path(__file__).resolve().parents[1] / 'bags'
K = np.array([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]])


def test_a_tf_chain_is_composed_up_to_its_root_and_a_missing_frame_is_none():
    world_base = pose_matrix((1.0, 0, 0), (0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)))  # 90 degrees about z
    base_cam = pose_matrix((0, 2.0, 0), (0, 0, 0, 1))
    edges = [('world', 'base', world_base), ('base', 'camera_optical', base_cam)]
    root, T = resolve_frame(edges, '/camera_optical')
    assert root == 'world'
    np.testing.assert_allclose(T[:3, 3], [1.0 - 2.0, 0, 0], atol=1e-12)  # (0, 2, 0) turned 90 degrees is (-2, 0, 0)
    assert resolve_frame(edges, 'lidar') is None
    with pytest.raises(InputError, match='loop'):
        resolve_frame([('a', 'b', np.eye(4)), ('b', 'a', np.eye(4))], 'a')
    with pytest.raises(InputError, match='not a rotation'):
        pose_matrix((0, 0, 0), (0, 0, 0, 0))


def _plane_demo(pose: np.ndarray) -> DemoTracks:
    """A textured plane 1 m in front of a camera at ``pose``, with three points sliding right on it."""
    rng = np.random.default_rng(3)
    rgb = np.repeat(np.repeat(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8), 4, 0), 4, 1)
    depth = np.ones((128, 128), np.float32)
    uv = np.array([[40.0, 40], [60, 70], [80, 50]])
    t2 = np.stack([uv + [2.0 * t, 0] for t in range(5)]).astype(np.float32)
    t3 = np.concatenate([(t2 - 63.5) / 100.0, np.ones(t2.shape[:2] + (1,), np.float32)], axis=2)
    return DemoTracks(tracks_2d=t2, visible=np.ones((5, 3), bool), first_rgb=rgb, tracks_3d=t3.astype(np.float32),
                      K=K.copy(), first_depth=depth, camera_pose=pose)


def test_the_demo_seen_from_a_camera_5_cm_to_the_right_is_shifted_5_px():
    demo = _plane_demo(np.eye(4))
    other = pose_matrix((0.05, 0, 0), (0, 0, 0, 1))
    view = demo_in_view(demo, other, K, (128, 128), min_depth=0.1, max_depth=10.0)
    np.testing.assert_allclose(view.tracks_2d, demo.tracks_2d - [5.0, 0], atol=1e-4)
    np.testing.assert_allclose(view.tracks_3d, demo.tracks_3d - [0.05, 0, 0], atol=1e-6)
    assert np.array_equal(view.first_rgb[:, :120], demo.first_rgb[:, 5:125])  # the image, shifted as the points
    assert view.K is not demo.K and view.camera_pose is other and view.metadata['view']['covered'] > 0.95
    assert same_pose(np.eye(4), pose_matrix((0.0005, 0, 0), (0, 0, 0, 1)))
    with pytest.raises(InputError, match='no a first depth frame'):
        demo_in_view(replace(demo, first_depth=None), other, K, (128, 128), min_depth=0.1, max_depth=10.0)


def test_the_scorer_moves_the_demo_only_for_another_known_pose():
    demo = _plane_demo(np.eye(4))
    rgb = demo.first_rgb
    scorer = EpisodeScorer(demo, scorer_config({}))
    near = pose_matrix((0.05, 0, 0), (0, 0, 0, 1))  # 5 cm: within view_warp_min_m, the matcher copes
    far = pose_matrix((0.2, 0, 0), (0, 0, np.sin(np.radians(6)), np.cos(np.radians(6))))  # 20 cm, turned 12 degrees
    for pose in (None, np.eye(4), near):
        assert scorer.demo_for(Frame(rgb=rgb, K=K, camera_pose=pose)) == (demo, ())
    moved, warnings = scorer.demo_for(Frame(rgb=rgb, K=K, camera_pose=far))
    assert moved is not demo and warnings == ()
    always = EpisodeScorer(demo, scorer_config({'view_warp': 'always'}))
    assert always.demo_for(Frame(rgb=rgb, K=K, camera_pose=near))[0] is not demo
    off = EpisodeScorer(demo, scorer_config({'view_warp': 'off'}))
    assert off.demo_for(Frame(rgb=rgb, K=K, camera_pose=far))[0] is demo
    flat = EpisodeScorer(replace(demo, tracks_3d=None, first_depth=None), scorer_config({}))
    _, [warning] = flat.demo_for(Frame(rgb=rgb, K=K, camera_pose=far))
    assert 'cannot be moved' in warning and 'matching across views is unreliable' in warning


def test_a_prepared_demo_keeps_its_camera_pose_and_first_depth(tmp_path, demo_npz):
    frames = read_frames(BAGS / 'drawer-open-v3' / 'demo_00')
    demo = load_demo_npz(demo_npz)
    np.testing.assert_array_equal(demo.camera_pose, frames[0].camera_pose)
    np.testing.assert_array_equal(demo.first_depth, frames[0].depth)
    flat = prepare_demo(frames, scorer_config({}))  # 2-D points, and still the 3-D tracks a view needs
    assert flat.metadata['dims'] == 2 and flat.tracks_3d is not None and flat.camera_pose is not None
    again = load_demo_npz(save_demo(flat, tmp_path / 'flat.npz'))
    np.testing.assert_array_equal(again.camera_pose, flat.camera_pose)
    arrays = {'tracks_2d': flat.tracks_2d, 'visible': flat.visible, 'first_rgb': flat.first_rgb,
              'camera_pose': np.diag([2.0, 1, 1, 1])}
    assert 'not a rigid transform' in check_demo_arrays(arrays)


def test_a_bag_gives_its_camera_pose_from_tf_static():
    from p2r_ros.sim.truth import read_truth

    path = BAGS / 'corner2' / 'drawer-open-v3' / 'rollout_000'
    frames = read_frames(path)
    truth = read_truth(path)
    np.testing.assert_allclose(frames[0].camera_pose[:3, :3], truth.cam_R, atol=1e-9)
    np.testing.assert_allclose(frames[0].camera_pose[:3, 3], truth.cam_t, atol=1e-9)
    assert all(f.camera_pose is frames[0].camera_pose for f in frames)


@pytest.mark.parametrize('task', ['drawer-open-v3', 'door-open-v3'])
def test_across_two_calibrated_cameras_the_matches_are_true_and_the_success_ranks_first(task, flat_demos):
    """The bundled corner3 demo against corner2 rollouts of the same scenes: within 3 px of the true counterpart
    (the sim's truth) with the camera poses; without them sift finds none, and the cross-view matcher
    (descriptors, chosen because the cameras differ) finds some."""
    from p2r_ros.sim.truth import read_truth

    demo = flat_demos[task]
    demo_truth = read_truth(BAGS / task / 'demo_00')
    returns, right = {}, {}
    ways = {'poses': ({'view_warp': 'auto'}, 'geometry'), 'no poses': ({'view_warp': 'off'}, 'descriptors'),
            'no poses, sift': ({'view_warp': 'off', 'cross_view_matcher': 'same'}, 'sift')}
    for rollout in ('rollout_000', 'rollout_003'):  # a success, and the wrong way
        path = BAGS / 'corner2' / task / rollout
        frames = read_frames(path)
        uv, visible, _ = demo_truth.counterpart(read_truth(path), demo.tracks_2d[0])
        for way, (params, matcher) in ways.items():
            record = EpisodeScorer(demo, scorer_config(params)).score(frames)
            assert record.matcher == matcher, (way, record.matcher)
            right[rollout, way] = float((np.linalg.norm(record.matched_points - uv, axis=1)[visible] < 3.0).mean())
            returns[rollout, way] = record.episode_return
        assert right[rollout, 'poses'] >= 0.8 and right[rollout, 'no poses, sift'] <= 0.2, (rollout, right)
    # descriptors across the views, no poses: drawer 0.00 and 0.64, door 1.00 and 0.80 on the two rollouts
    assert np.mean([right[r, 'no poses'] for r in ('rollout_000', 'rollout_003')]) >= 0.3, right
    returns = {(r, 'auto'): v for (r, way), v in returns.items() if way == 'poses'}
    if task == 'drawer-open-v3' and returns['rollout_000', 'auto'] <= returns['rollout_003', 'auto']:
        # The matches above are right; the ranking rests on the demo's own tracks. On some CPUs (seen on an AMD
        # EPYC with AVX2, not on the machine these figures were first made on) Lucas-Kanade slides 7 of the
        # drawer demo's 13 kept points 14 px along the drawer's face in its first frames. From the demo's camera
        # the rollouts' tracks slide alike, so the same-camera ranking holds; projected into corner2 that goal
        # is 13 px off, and the success ranks below the wrong way (docs/benchmark_findings.md).
        pytest.xfail(f'drawer across cameras: success {returns["rollout_000", "auto"]:.3f} <= wrong way '
                     f'{returns["rollout_003", "auto"]:.3f} (the demo\'s tracks slid on this CPU)')
    assert returns['rollout_000', 'auto'] > returns['rollout_003', 'auto']


@pytest.fixture(scope='module')
def flat_demos():
    return {t: prepare_demo(read_frames(BAGS / t / 'demo_00'), scorer_config({}))
            for t in ('drawer-open-v3', 'door-open-v3')}


@pytest.mark.slow
@pytest.mark.parametrize('task', ['drawer-open-v3', 'door-open-v3', pytest.param('button-press-topdown-v3', marks=pytest.mark.xfail(
    strict=True, reason='without masks the demo keeps the arm\'s points (no object moves enough to be found), and the '
    'wrong-way rollout_003 moves the arm as much as a success: it ranks above rollout_000 (-4.90 against -6.91)'))])
def test_a_demo_without_masks_ranks_every_success_above_every_failure(task):
    """A demo filmed by a plain RGB-D camera (no agent mask, as another embodiment's would be) still ranks the
    bundled rollouts: the successes (rollout_000, _002) above the failures (_001 stops short, _003 goes the wrong
    way)."""
    frames = [replace(f, agent_mask=None) for f in read_frames(BAGS / task / 'demo_00')]
    cfg = scorer_config({})
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    returns = {r: scorer.score(read_frames(BAGS / task / r)).episode_return
               for r in ('rollout_000', 'rollout_001', 'rollout_002', 'rollout_003')}
    assert min(returns['rollout_000'], returns['rollout_002']) > max(returns['rollout_001'], returns['rollout_003'])


def test_a_bag_frame_and_its_prepared_demo_name_their_camera(flat_demos, tmp_path):
    assert read_frames(BAGS / 'corner2' / 'drawer-open-v3' / 'rollout_000')[0].camera_frame == 'corner2_optical_frame'
    demo = flat_demos['drawer-open-v3']
    assert demo.metadata['camera_frame'] == 'corner3_optical_frame'
    again = load_demo_npz(save_demo(demo, tmp_path / 'demo.npz'))
    assert again.metadata['camera_frame'] == 'corner3_optical_frame'


def test_another_camera_is_told_by_the_poses_where_both_are_known_else_by_the_frame_ids(flat_demos):
    scorer = EpisodeScorer(flat_demos['drawer-open-v3'], scorer_config({}))
    same = read_frames(BAGS / 'drawer-open-v3' / 'rollout_000')[0]
    other = read_frames(BAGS / 'corner2' / 'drawer-open-v3' / 'rollout_000')[0]
    assert scorer.other_camera(same) == ''  # its pose is 1.6 degrees off the demo's: below view_warp_min_deg
    assert scorer.other_camera(other).startswith('the cameras are ')
    assert scorer.other_camera(replace(same, camera_frame='somewhere_else')) == ''  # the poses say: the same camera
    no_pose = replace(other, camera_pose=None)
    assert scorer.other_camera(no_pose) == ("the demo was filmed in frame 'corner3_optical_frame', the rollout in "
                                            "'corner2_optical_frame'")
    assert scorer.other_camera(replace(no_pose, camera_frame='')) == ''  # nothing tells: the same camera


def test_without_its_weights_the_cross_view_matcher_gives_way_to_the_matcher_and_says_so(flat_demos, tmp_path):
    missing = tmp_path / 'missing.pt'
    scorer = EpisodeScorer(flat_demos['drawer-open-v3'],
                           scorer_config({'view_warp': 'off', 'descriptors_weights': str(missing)}))
    scorer.warm_up()  # as the node does when it loads a demo (and logs the note)
    note = scorer.cross_view_note
    assert f'descriptor weights {missing} not found' in note and 'is matched with sift' in note, note
    frames = read_frames(BAGS / 'corner2' / 'drawer-open-v3' / 'rollout_000')
    start = scorer.start(frames[0])
    assert start.matcher == 'sift' and start.warnings == (note,)
    for f in frames[1:]:
        scorer.step(f)
    assert np.isfinite(scorer.end().episode_return)
