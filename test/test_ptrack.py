"""The ptrack tracker: its training loop, its shipped weights on an occlusion, and its training data's truth."""

from __future__ import annotations

import numpy as np
import pytest

from p2r_ros.core.types import Frame


def _noise(rng: np.random.Generator, h: int, w: int, cells: int, lo: float, hi: float) -> np.ndarray:
    import cv2

    small = rng.uniform(lo, hi, (cells, cells, 3)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def occlusion_video(frames: int = 40, seed: int = 0) -> dict[str, np.ndarray]:
    """A textured square sliding right (1 px a frame) on a textured table, and a dark bar (an arm) sweeping left
    (2 px a frame) over the square and over the table. Returns ``rgb (T, 128, 128, 3)``, the true ``tracks (T, 3,
    2)`` of the square's centre, a point on it and a table point the bar passes over, and their ``visible (T, 3)``."""
    rng = np.random.default_rng(seed)
    h = w = 128
    table = _noise(rng, h, w, 24, 60, 200)
    square = _noise(rng, 24, 24, 6, 0, 255)
    bar = np.array([70.0, 30.0, 30.0])
    pts0 = np.array([[30.0, 64.0], [36.0, 58.0], [92.0, 100.0]])
    rgb, tracks, vis = [], [], []
    for t in range(frames):
        img = table.copy()
        sx = 30 + t  # the square's centre
        img[52:76, sx - 12:sx + 12] = square
        bx = 110 - 2 * t  # the bar's left edge
        x0, x1 = max(0, bx), max(0, min(w, bx + 14))
        if x1 > x0:
            img[:, x0:x1] = bar + rng.normal(0, 3, (h, x1 - x0, 3))
        p = pts0.copy()
        p[:2, 0] += t
        covered = (p[:, 0] >= bx - 0.5) & (p[:, 0] <= bx + 13.5)
        rgb.append(np.clip(img, 0, 255).astype(np.uint8))
        tracks.append(p)
        vis.append(~covered)
    return {'rgb': np.stack(rgb), 'tracks': np.stack(tracks).astype(np.float32), 'visible': np.stack(vis)}


def test_training_lowers_the_loss_and_its_weights_load_and_track(tmp_path):
    pytest.importorskip('torch')
    from p2r_ros.backends.ptrack import PtrackTracker, load_weights, save_weights
    from p2r_ros.core.track import track_sequence
    from p2r_ros.train.tracker import ClipSet, train

    for s in range(3):
        v = occlusion_video(frames=12, seed=s)
        np.savez_compressed(tmp_path / f'clip{s}.npz', kind=np.array('test'), **v)
    clips = ClipSet(sorted(tmp_path.glob('*.npz')))
    arch = {'widths': [8, 16, 16], 'dims': [8, 8, 8], 'hidden': 32}
    net, report = train(clips, iters=60, batch=2, targets=3, points=8, lr=3e-3, arch=arch, log=lambda _: None)
    loss = report['loss']
    assert len(loss) == 6
    assert np.mean(loss[-2:]) < np.mean(loss[:2]), loss
    save_weights(net, tmp_path / 'w.pt', arch=arch, max_side_px=256)
    net2, header = load_weights(tmp_path / 'w.pt')
    v = occlusion_video(frames=6)
    frames = [Frame(rgb=im, stamp_ns=i) for i, im in enumerate(v['rgb'])]
    tracks, visible = track_sequence(PtrackTracker(net2, header), frames, v['tracks'][0])
    assert tracks.shape == (6, 3, 2) and visible.shape == (6, 3)
    assert np.isfinite(tracks).all()


def test_a_fine_tune_starts_from_its_weights_and_keeps_their_network(tmp_path):
    torch = pytest.importorskip('torch')
    from p2r_ros.backends.ptrack import build_net, save_weights
    from p2r_ros.train.tracker import ClipSet, train

    for s in range(2):
        np.savez_compressed(tmp_path / f'clip{s}.npz', kind=np.array('test'), **occlusion_video(frames=12, seed=s))
    clips = ClipSet(sorted(tmp_path.glob('*.npz')))
    arch = {'widths': [8, 16, 16], 'dims': [8, 8, 8], 'hidden': 32}
    torch.manual_seed(3)
    base = build_net(arch)
    save_weights(base, tmp_path / 'base.pt', arch=arch, max_side_px=256, info={'iters': 7})
    # No step at all (lr 0): the fine-tune's network is the initial weights, not a fresh one.
    net, report = train(clips, iters=2, batch=1, targets=3, points=4, lr=0.0, init=tmp_path / 'base.pt',
                        query_template=1.0, log=lambda _: None)
    for (k, a), b in zip(base.state_dict().items(), net.state_dict().values()):
        assert torch.equal(a, b), k
    assert report['settings']['arch'] == {**arch}
    assert report['settings']['init_info'] == {'iters': 7} and report['settings']['query_template'] == 1.0


def test_the_query_template_share_sets_the_second_template_to_the_query(tmp_path):
    from p2r_ros.train.tracker import ClipSet

    np.savez_compressed(tmp_path / 'clip.npz', kind=np.array('test'), **occlusion_video(frames=12, seed=0))
    clips = ClipSet([tmp_path / 'clip.npz'])
    rng = np.random.default_rng(0)
    b = clips.sample(rng, 4, 3, 8, query_template=1.0)
    assert (b['template_idx'] == 0).all()
    b = clips.sample(rng, 4, 3, 8, query_template=0.0)
    assert (b['template_idx'] > 0).any()  # the latest visible frame, most often a later one


def test_weights_that_do_not_load_give_one_line(tmp_path):
    pytest.importorskip('torch')
    from p2r_ros.backends.ptrack import load_weights
    from p2r_ros.errors import BackendError

    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'not a torch file at all')
    with pytest.raises(BackendError) as err:
        load_weights(bad)
    msg = str(err.value)
    assert '\n' not in msg and 'weights_only' not in msg and 'p2r-train tracker' in msg
    with pytest.raises(BackendError, match='not found'):
        load_weights(tmp_path / 'missing.pt')


@pytest.mark.xfail(strict=True, reason='the shipped ptrack keeps the square visible under the flat bar, and drags '
                   'the table point with it (docs/backends.md, ptrack)')
def test_the_shipped_tracker_lets_go_under_an_occluder_and_finds_the_point_again():
    """The square is hidden while the bar covers it and found within 1 px after; the table point the bar passes
    over stays where it is."""
    pytest.importorskip('torch')
    from p2r_ros.config import scorer_config
    from p2r_ros.core.track import make_tracker, track_sequence

    v = occlusion_video()
    frames = [Frame(rgb=im, stamp_ns=i) for i, im in enumerate(v['rgb'])]
    tracks, visible = track_sequence(make_tracker(scorer_config(tracker='ptrack')), frames, v['tracks'][0])
    truth, tvis = v['tracks'], v['visible']
    err = np.linalg.norm(tracks - truth, axis=-1)
    for i in range(3):
        hidden = np.flatnonzero(~tvis[:, i])
        assert len(hidden) >= 4
        # Hidden while covered (all but the frames at the bar's edges).
        assert (~visible[hidden[1:-1], i]).mean() >= 0.75, (i, visible[hidden, i])
        after = np.arange(hidden[-1] + 3, len(frames))
        assert len(after) >= 5
        assert visible[after, i].all(), (i, visible[after, i])
        assert np.median(err[after, i]) <= 1.0, (i, err[after, i])
    # The table point is never dragged: at most 1 px from where it is, in every frame.
    assert err[:, 2].max() <= 1.0, err[:, 2]


@pytest.mark.slow
def test_true_tracks_agree_with_the_renderer_on_a_box_moved_by_a_known_displacement():
    from p2r_ros.sim.trackdata import clip_from_truth, in_fresh_process, render_plan

    xml = """<mujoco><visual><map znear="0.01" zfar="20"/></visual>
      <worldbody><light directional="true" dir="0 0 -1"/><geom type="plane" size="1 1 0.1" rgba="0.3 0.5 0.3 1"/>
        <camera name="cam" pos="0 0 1" xyaxes="1 0 0 0 1 0" fovy="45"/>
        <body name="box" mocap="true"><geom type="box" size="0.05 0.05 0.05" rgba="0.9 0.2 0.2 1"/></body>
      </worldbody></mujoco>"""
    dx = 0.05
    pos = np.array([[0.0, 0.0, 0.05], [dx, 0.0, 0.05]])
    quat = np.array([[1.0, 0, 0, 0]] * 2)
    rgb, truth = in_fresh_process(render_plan, xml, {'box': (pos, quat)}, 2, 128)
    f = 0.5 * 128 / np.tan(np.deg2rad(45) / 2)
    expected = f * dx / (1.0 - 0.1)  # the top face is 0.9 m from the camera
    start = np.array([[63.5, 63.5], [60.0, 66.0]])
    tt = truth.tracks(start)
    moved = tt.tracks[1] - tt.tracks[0]
    np.testing.assert_allclose(moved[:, 0], expected, atol=0.05)
    np.testing.assert_allclose(moved[:, 1], 0.0, atol=0.05)
    assert tt.visible.all()
    assert truth.moved_bodies == [truth.body_at(start[:1])[0]]
    # The renderer agrees: the box's top face (its pixels 0.9 m away) moved by the same, and the frame shows it.
    box = truth.moved_bodies[0]
    top = [np.argwhere((truth.segmentation[t].astype(int) - 1 == box) & (np.abs(truth.depth[t] - 0.9) < 0.005))
           .mean(axis=0)[::-1] for t in range(2)]
    np.testing.assert_allclose(top[1] - top[0], [expected, 0.0], atol=0.5)
    assert np.abs(rgb[1].astype(int) - rgb[0].astype(int)).max() > 50
    # A clip cut from it, cropped, keeps the depth, the intrinsics of its crop and each query's body: the box
    # top's queries, lifted through them, lie on the top face (centred on the optical axis, 0.9 m away; the
    # uncropped intrinsics would move them by the crop's offset).
    clip = clip_from_truth(rgb, truth, 0, 2, np.random.default_rng(0), crop=64)
    assert clip['rgb'].shape[1:3] == clip['depth'].shape[1:] == (64, 64)
    on_box = clip['body'] == box
    assert on_box.sum() >= 5 and list(clip['moved_bodies']) == [box]
    u, v = clip['tracks'][0, on_box].T
    z = clip['depth'][0][np.rint(v).astype(int), np.rint(u).astype(int)]
    Kc = clip['K']
    x, y = (u - Kc[0, 2]) * z / Kc[0, 0], (v - Kc[1, 2]) * z / Kc[1, 1]
    top_face = np.abs(z - 0.9) < 0.005
    assert top_face.sum() >= 3
    assert np.abs(x[top_face]).max() <= 0.056 and np.abs(y[top_face]).max() <= 0.056  # half a pixel: 3 mm


@pytest.mark.slow
def test_a_randomized_clip_has_true_tracks_visible_in_its_query_frame(tmp_path):
    from p2r_ros.sim.trackdata import SceneSpec, in_fresh_process, load_clip, make_scene_clip

    res = in_fresh_process(make_scene_clip, SceneSpec(out=str(tmp_path / 'c.npz'), seed=3, frames=6))
    assert 'error' not in res, res
    clip = load_clip(tmp_path / 'c.npz')
    assert clip['rgb'].shape == (6, 128, 128, 3)
    assert clip['visible'][0].all() and np.isfinite(clip['tracks']).all()
    assert (~clip['visible']).any()  # the arm or another object hides some points
    n = clip['tracks'].shape[1]
    assert clip['depth'].shape == (6, 128, 128) and clip['K'].shape == (3, 3) and clip['body'].shape == (n,)
    assert (clip['body'] >= 0).all() and np.isin(clip['body'], clip['moved_bodies']).any()
    # The TAP-Vid figures of the oracle's points (on the moved bodies), by Lucas-Kanade and the object tracker
    # over it in the clip's depth; a clip written without depth and bodies is left out of them.
    from p2r_ros.bench.points import oracle_tracker
    from p2r_ros.config import scorer_config
    from p2r_ros.core.objtrack import ObjectTracker
    from p2r_ros.core.track import make_tracker
    from p2r_ros.train.tracker import evaluate_clips

    icp = scorer_config(object_tracker='icp')
    made = []

    def objects(bodies, size):
        made.append(oracle_tracker(make_tracker(icp), bodies, size[1], icp, masks=False))
        return made[-1]

    old = tmp_path / 'old.npz'
    np.savez(old, **{k: clip[k] for k in ('rgb', 'tracks', 'visible', 'kind')})
    got = evaluate_clips({'lk': lambda *_: make_tracker(scorer_config()), 'icp': objects}, [tmp_path / 'c.npz', old],
                         on='moved')
    assert set(got) == {'lk', 'icp'} and got['icp']['clips'] == 1
    assert isinstance(made[0], ObjectTracker) and made[0].models
    assert all(0.0 <= v <= 1.0 for m in got.values() for k, v in m.items() if k != 'clips')


def test_only_allowed_tasks_reach_a_model():
    from p2r_ros.errors import InputError
    from p2r_ros.sim.multiview import TRAIN_TASKS as DESCRIPTOR_TASKS
    from p2r_ros.sim.trackdata import TRAIN_TASKS, check_train_tasks

    with pytest.raises(InputError, match='drawer-open-v3'):
        check_train_tasks(['drawer-open-v3'])
    check_train_tasks(TRAIN_TASKS)
    assert set(DESCRIPTOR_TASKS) <= set(TRAIN_TASKS)


@pytest.mark.xfail(strict=True, reason='the shipped descriptor weights were trained on drawer-close, door-close and '
                   'button-press too, before the list of allowed tasks; they are to be retrained on the list')
def test_the_shipped_descriptor_weights_saw_only_allowed_tasks():
    import json
    from pathlib import Path

    from p2r_ros.sim.trackdata import TRAIN_TASKS

    report = json.loads((Path(__file__).resolve().parents[1] / 'p2r_ros' / 'weights' / 'descriptors.pt.json').read_text())
    assert set(report['tasks']) <= set(TRAIN_TASKS)


def test_the_shipped_tracker_weights_saw_only_allowed_tasks():
    import json
    from pathlib import Path

    from p2r_ros.sim.trackdata import TRAIN_TASKS

    report = json.loads((Path(__file__).resolve().parents[1] / 'p2r_ros' / 'weights' / 'ptrack.pt.json').read_text())
    assert report['tasks'] and set(report['tasks']) <= set(TRAIN_TASKS)
    assert report['validation']['ptrack']['average_jaccard'] > report['validation']['lk']['average_jaccard']
