"""The descriptors matcher: true correspondences between calibrated views, multi-view recordings, training,
weights on disk, and matching with the shipped weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip('torch')

from p2r_ros.backends.descriptors import (DEFAULT_WEIGHTS, DescriptorMatcher, bilinear, build_net,  # noqa: E402
                                          load_weights, save_weights)
from p2r_ros.cli.train import main as train_main  # noqa: E402
from p2r_ros.config import scorer_config  # noqa: E402
from p2r_ros.core.match import make_matcher  # noqa: E402
from p2r_ros.core.views import correspondence, pose_matrix  # noqa: E402
from p2r_ros.errors import BackendError, InputError  # noqa: E402
from p2r_ros.io.bag import read_frames  # noqa: E402

BAGS = Path(__file__).resolve().parents[1] / 'bags'
K = np.array([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]])


def test_a_pixel_corresponds_where_the_other_calibrated_camera_sees_its_surface_and_not_where_it_is_hidden():
    depth = np.ones((128, 128), np.float32)  # a wall 1 m in front of camera a
    b = pose_matrix((0.05, 0, 0), (0, 0, 0, 1))  # camera b, 5 cm to the right: the wall 5 px to the left
    uv, valid = correspondence(depth, K, np.eye(4), depth, K, b)
    assert valid[:, 5:].all() and not valid[:, :5].any()  # the left 5 columns fall outside b's image
    np.testing.assert_allclose(uv[40, 60], [55.0, 40.0], atol=1e-4)
    hidden = depth.copy()
    hidden[30:50, 50:60] = 0.5  # b sees something nearer there
    uv, valid = correspondence(depth, K, np.eye(4), hidden, K, b)
    assert not valid[30:50, 55:65].any() and valid[60, 60]
    back, ok = correspondence(depth, K, b, depth, K, np.eye(4))  # and back again: the same pixel
    np.testing.assert_allclose(back[40, 55], [60.0, 40.0], atol=1e-4)


@pytest.fixture(scope='module')
def multiview_bag(tmp_path_factory) -> Path:
    from p2r_ros.sim.multiview import MultiViewSpec, build_multiview

    out = tmp_path_factory.mktemp('mv') / 'mv_000'
    results = build_multiview([MultiViewSpec(task='drawer-close-v3', out=str(out), cameras=('corner2', 'corner3'),
                                             size=64, stride=4, max_steps=12)], workers=1)
    assert results and 'error' not in results[0], results
    return out


@pytest.mark.slow
def test_a_multiview_bag_holds_each_camera_with_its_pose_and_the_views_agree_on_the_scene(multiview_bag):
    from p2r_ros.train.descriptors import find_cameras, load_scenes

    assert find_cameras(multiview_bag) == ['/corner2', '/corner3']
    scenes = load_scenes([multiview_bag])
    assert len(scenes) == 4 and all(len(s) == 2 for s in scenes)
    a, b = scenes[0]
    assert not np.allclose(a.pose, b.pose)
    uv, valid = correspondence(a.depth, a.K, a.pose, b.depth, b.K, b.pose)
    assert valid.mean() > 0.1  # the two corner cameras see a good part of one table
    # A true counterpart looks alike: colours at corresponding pixels are closer than at random pixels.
    ys, xs = np.nonzero(valid)
    ub, vb = np.round(uv[ys, xs]).astype(int).T
    same = np.abs(a.rgb[ys, xs].astype(int) - b.rgb[vb, ub].astype(int)).mean()
    rng = np.random.default_rng(0)
    other = np.abs(a.rgb[ys, xs].astype(int) - b.rgb[rng.permutation(vb), rng.permutation(ub)].astype(int)).mean()
    assert same < 0.5 * other
    with pytest.raises(InputError, match='at least two calibrated RGB-D cameras'):
        load_scenes([BAGS / 'drawer-open-v3' / 'demo_00'])


@pytest.mark.slow
def test_training_on_a_tiny_multiview_set_lowers_the_loss_and_the_weights_load_back_bit_identical(
        multiview_bag, tmp_path):
    out = tmp_path / 'desc.pt'
    threads = torch.get_num_threads()
    rc = train_main(['descriptors', '--data', str(multiview_bag.parent), '--out', str(out), '--iters', '60',
                     '--batch', '2', '--input-px', '64', '--threads', '1'])
    assert rc == 0 and out.is_file() and torch.get_num_threads() == threads  # --threads is the run's alone
    import json

    report = json.loads(Path(str(out) + '.json').read_text())
    loss = np.array(report['loss'])
    assert len(loss) == 60 and loss[-15:].mean() < 0.8 * loss[:15].mean()
    net, header = load_weights(out)
    blob = torch.load(out, map_location='cpu', weights_only=True)
    again = tmp_path / 'again.pt'
    save_weights(net, again, dim=header['dim'], widths=tuple(header['widths']), input_px=header['input_px'],
                 info=header['info'])
    reloaded, _ = load_weights(again)
    for k, v in blob['state_dict'].items():
        assert torch.equal(v, net.state_dict()[k]) and torch.equal(v, reloaded.state_dict()[k])
    x = torch.rand(1, 3, 64, 64)
    with torch.inference_mode():
        assert torch.equal(net(x), reloaded(x))
    assert train_main(['descriptors', '--data', str(tmp_path / 'nothing'), '--out', str(out)]) == 2


def test_weights_that_are_missing_foreign_or_of_another_network_are_refused_with_what_to_do(tmp_path):
    with pytest.raises(BackendError, match='not found; train them with p2r-train descriptors'):
        load_weights(tmp_path / 'none.pt')
    torch.save({'state_dict': {}}, tmp_path / 'foreign.pt')
    with pytest.raises(BackendError, match='not a p2r descriptors file'):
        load_weights(tmp_path / 'foreign.pt')
    save_weights(build_net(8, (8, 8, 8)), tmp_path / 'small.pt', dim=8, widths=(8, 8, 8), input_px=64)
    blob = torch.load(tmp_path / 'small.pt', weights_only=True)
    blob['widths'] = [16, 16, 16]
    torch.save(blob, tmp_path / 'wrong.pt')
    with pytest.raises(BackendError, match='do not fit their network'):
        load_weights(tmp_path / 'wrong.pt')
    (tmp_path / 'junk.pt').write_bytes(b'not a torch file')
    with pytest.raises(BackendError, match='unreadable'):
        load_weights(tmp_path / 'junk.pt')


def test_the_multiview_recorder_refuses_unknown_tasks_and_a_single_camera_in_one_line(tmp_path, capsys):
    from p2r_ros.cli.sim import main as sim_main

    assert sim_main(['multiview', '--tasks', 'bogus-v3', '--out', str(tmp_path)]) == 2
    assert 'unknown Meta-World task(s) bogus-v3' in capsys.readouterr().err
    assert sim_main(['multiview', '--cameras', 'corner', '--out', str(tmp_path)]) == 2
    assert '--cameras needs at least two cameras' in capsys.readouterr().err


def test_bilinear_sampling_reads_a_linear_map_exactly():
    yy, xx = np.mgrid[0:8, 0:10].astype(np.float32)
    fmap = np.stack([xx, yy], axis=-1)
    xy = np.array([[2.25, 3.5], [0.0, 0.0], [8.9, 6.1]], np.float32)
    np.testing.assert_allclose(bilinear(fmap, xy), xy, atol=1e-5)


def test_the_shipped_weights_find_a_bundled_demos_points_in_its_own_first_frame_shifted():
    assert DEFAULT_WEIGHTS.is_file(), 'the package ships descriptors.pt (p2r-train descriptors writes it)'
    matcher = make_matcher(scorer_config({'matcher': 'descriptors'}))
    assert isinstance(matcher, DescriptorMatcher)
    rgb = read_frames(BAGS / 'drawer-open-v3' / 'demo_00', use_depth=False, use_agent_mask=False)[0].rgb
    shifted = np.zeros_like(rgb)
    shifted[:, 6:] = rgb[:, :-6]  # the same scene, 6 px to the right
    pts = np.array([[u, v] for u in range(40, 90, 10) for v in range(40, 90, 10)], np.float32)
    res = matcher.match(rgb, pts, shifted)
    err = np.linalg.norm(res.points - (pts + [6.0, 0.0]), axis=1)
    assert np.median(err) < 1.5 and res.confidence.min() >= 0 and res.confidence.max() <= 1
    with pytest.raises(InputError, match='uint8 RGB'):
        matcher.match(rgb.astype(np.float32), pts, shifted)
    with pytest.raises(BackendError, match='not found'):
        make_matcher(scorer_config({'matcher': 'descriptors', 'descriptors_weights': '/nonexistent.pt'}))
