"""Compressed image transports: the compressedDepth codec, and bags that hold compressed colour and depth."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import BAGS

from p2r_ros.errors import BagError, InputError
from p2r_ros.io import images
from p2r_ros.io.bag import CameraTopics, read_frames
from p2r_ros.io.transcode import compress_bag


def _msg(fmt: str, data: bytes) -> SimpleNamespace:
    return SimpleNamespace(format=fmt, data=data)


def _depth_scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.3, 9.5, (48, 64)).astype(np.float32)
    z[0, :5] = np.nan
    z[1, :5] = 0.0
    z[2, :5] = 12.0  # beyond depth_max: no return
    return z


def test_compressed_depth_16uc1_round_trip_is_exact_in_millimetres():
    z = _depth_scene()
    fmt, data = images.compressed_depth_message(z, '16UC1')
    assert fmt == '16UC1; compressedDepth png'
    back = images.compressed_depth_to_metres(_msg(fmt, data))
    mm = np.rint(np.nan_to_num(z, nan=0.0) * 1000.0)
    mm[mm > 10000] = 0
    np.testing.assert_array_equal(np.rint(back * 1000.0), mm)
    # The plugin's older format string (no codec named) is the same PNG.
    np.testing.assert_array_equal(images.compressed_depth_to_metres(_msg('16UC1; compressedDepth', data)), back)


def test_compressed_depth_32fc1_round_trip_stays_within_the_quantization():
    z = _depth_scene(1)
    fmt, data = images.compressed_depth_message(z, '32FC1', depth_max=10.0, depth_quantization=100.0)
    back = images.compressed_depth_to_metres(_msg(fmt, data))
    valid = np.isfinite(z) & (z > 0) & (z < 10.0)
    qa = 100.0 * 101.0
    # One step of the truncated inverse depth is z^2 / depthQuantA metres; decoding never comes out nearer.
    err = back[valid] - z[valid]
    assert np.all(err >= -1e-5 * z[valid]) and np.all(err <= z[valid] ** 2 / qa * 1.001 + 1e-6), err.max()
    assert np.isnan(back[~valid]).all()


@pytest.mark.parametrize('fmt, data, reason', [
    ('16UC1; compressedDepth png', b'\0' * 12, 'truncated'),
    ('16UC1; compressedDepth png', b'\0' * 12 + b'not a png', 'not a 16-bit'),
    ('32FC1; compressedDepth png', b'', 'truncated'),
    ('16UC1; compressedDepth rvl', b'\0' * 40, 'rvl'),
    ('rgb8; compressedDepth png', b'\0' * 40, "'rgb8' depth"),
    ('16UC1; compressedDepth zstd', b'\0' * 40, 'unknown compressedDepth format'),
])
def test_malformed_compressed_depth_is_refused_with_a_reason(fmt, data, reason):
    with pytest.raises(InputError, match=reason):
        images.compressed_depth_to_metres(_msg(fmt, data), 'depth')


def test_a_32fc1_header_without_quantization_is_refused():
    fmt, data = images.compressed_depth_message(_depth_scene(), '32FC1')
    broken = images.COMPRESSED_DEPTH_HEADER.pack(0, 0.0, 0.0) + data[images.COMPRESSED_DEPTH_HEADER.size:]
    with pytest.raises(InputError, match='malformed header'):
        images.compressed_depth_to_metres(_msg(fmt, broken))


@pytest.fixture(scope='module')
def twins(tmp_path_factory):
    """``bags/drawer-open-v3/rollout_000`` and its compressed twin (jpeg colour, 16UC1 compressedDepth), and a
    bag that holds both."""
    d = tmp_path_factory.mktemp('transport')
    raw = BAGS / 'drawer-open-v3' / 'rollout_000'
    return SimpleNamespace(raw=raw, packed=compress_bag(raw, d / 'packed'),
                           both=compress_bag(raw, d / 'both', keep_raw=True))


def _read(path: Path, **kw):
    from p2r_ros.io.bag import BagFrameReader

    with BagFrameReader(path, CameraTopics(**kw)) as reader:
        frames = list(reader.frames())
    return frames, reader.problems, reader.topics


def test_a_compressed_bag_is_read_from_its_subtopics_with_the_same_depth(twins):
    raw, raw_problems, _ = _read(twins.raw)
    packed, problems, topics = _read(twins.packed)
    assert topics.color == '/camera/color/image_raw/compressed'
    assert topics.depth == '/camera/depth/image_raw/compressedDepth'
    assert problems == raw_problems
    assert len(packed) == len(raw) == 51
    for a, b in zip(raw, packed):
        assert b.depth is not None and b.K is not None
        np.testing.assert_array_equal(np.nan_to_num(a.depth), np.nan_to_num(b.depth))
        assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() < 4.0  # jpeg at quality 90


def test_transport_chooses_where_a_bag_has_both(twins):
    assert _read(twins.both)[2].color == '/camera/color/image_raw'
    assert _read(twins.both, transport='compressed')[2].depth == '/camera/depth/image_raw/compressedDepth'
    with pytest.raises(BagError, match='no topic /camera/color/image_raw;'):
        _read(twins.packed, transport='raw')


def _with_rvl_depth(src: Path, dst: Path) -> Path:
    """``src`` with its compressedDepth messages relabelled as rvl (a codec the reader refuses)."""
    from rosbags.highlevel import AnyReader

    from p2r_ros.io.bag import open_writer, typestore

    ts = typestore()
    with open_writer(dst) as writer, AnyReader([src], default_typestore=ts) as reader:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for c, t, raw in reader.messages():
            if c.topic.endswith('compressedDepth'):
                msg = reader.deserialize(raw, c.msgtype)
                msg.format = '16UC1; compressedDepth rvl'
                raw = ts.serialize_cdr(msg, c.msgtype)
            writer.write(conns[c.id], t, raw)
    return dst


def test_depth_that_never_decodes_says_why_and_that_no_frame_has_it(tmp_path, twins):
    """Every depth message unusable: the problems give the reason, and say that no frame has depth (not that
    "some frames" lack it)."""
    frames, problems, _ = _read(_with_rvl_depth(twins.packed, tmp_path / 'rvl'))
    assert len(frames) == 51 and all(f.depth is None for f in frames)
    assert any('compressedDepth rvl' in p and 'png' in p for p in problems), problems
    assert any('no frame on /camera/color/image_raw/compressed has depth' in p for p in problems), problems
    assert not any('some frames' in p and 'depth' in p for p in problems), problems


def _rewards(out: Path) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {}
    with (out / 'rewards.csv').open() as fh:
        for row in csv.DictReader(fh):
            rows.setdefault(row['episode'], []).append(float(row['reward']))
    return rows


@pytest.mark.slow
def test_compressed_twins_rescore_near_the_raw_rewards_and_rank_the_same(tmp_path, demo_npz):
    """jpeg at quality 90 moves a return by 1 to 3 % on these 128 px bags (docs/transports.md): the points' matches
    and tracks see other pixels. The success still ranks above the failure."""
    from p2r_ros.cli.rescore import main

    raw = [BAGS / 'drawer-open-v3' / r for r in ('rollout_000', 'rollout_003')]
    packed = [compress_bag(b, tmp_path / b.name) for b in raw]
    for name, bags in (('raw', raw), ('packed', packed)):
        assert main(['--demo', str(demo_npz), '--out', str(tmp_path / f'out_{name}'), *map(str, bags), '--no-plots',
                     '--set', 'point_dims=auto']) == 0
    a, b = _rewards(tmp_path / 'out_raw'), _rewards(tmp_path / 'out_packed')
    assert sorted(a) == sorted(b) == ['rollout_000', 'rollout_003']
    for ep in a:
        ra, rb = np.array(a[ep]), np.array(b[ep])
        assert len(ra) == len(rb) == 51
        assert abs(rb.mean() - ra.mean()) <= 0.05 * abs(ra.mean()), (ep, ra.mean(), rb.mean())
    assert np.mean(b['rollout_000']) > np.mean(b['rollout_003'])


def _textured(h=96, w=128, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.resize(rng.uniform(0, 255, (h // 8, w // 8, 3)).astype(np.float32), (w, h),
                      interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


@pytest.mark.parametrize('model, D', [('plumb_bob', [-0.25, 0.08, 0.001, -0.002, 0.0]),
                                      ('rational_polynomial', [-0.2, 0.05, 0.001, 0.001, 0.0, 0.02, 0.0, 0.0]),
                                      ('equidistant', [0.05, -0.01, 0.002, 0.0])])
def test_rectify_is_opencvs_undistort_and_inverts_the_lens(model, D):
    import cv2

    from p2r_ros.io.transcode import distortion_maps

    K = np.array([[110.0, 0, 63.5], [0, 110.0, 47.5], [0, 0, 1]])
    cam = images.camera_model(SimpleNamespace(k=K.ravel(), distortion_model=model, d=D))
    assert cam.distorted and cam.model == model
    pinhole = _textured()
    lens = cv2.remap(pinhole, *distortion_maps(K, model, np.array(D), 96, 128), cv2.INTER_LINEAR)
    back = cam.rectify(lens)
    if model == 'equidistant':
        want = cv2.fisheye.undistortImage(lens, K, np.array(D), Knew=K)
    else:
        want = cv2.undistort(lens, K, np.array(D))
    inner = (slice(12, -12), slice(16, -16))
    assert np.abs(back[inner].astype(int) - want[inner].astype(int)).max() <= 1
    assert np.abs(back[inner].astype(int) - pinhole[inner].astype(int)).mean() < 3.0  # the lens, undone
    depth = np.full((96, 128), 1.5, np.float32)
    assert set(np.unique(cam.rectify(depth, nearest=True))) <= {0.0, 1.5}  # no depth mixed


def test_a_camera_info_without_distortion_is_a_pinhole_and_an_unknown_model_is_refused():
    K = np.array([100.0, 0, 31.5, 0, 100.0, 23.5, 0, 0, 1])
    assert not images.camera_model(SimpleNamespace(k=K, distortion_model='plumb_bob', d=[0.0] * 5)).distorted
    assert not images.camera_model(SimpleNamespace(k=K, distortion_model='', d=[])).distorted
    with pytest.raises(InputError, match="distortion model 'fisheye62'.*image_proc"):
        images.camera_model(SimpleNamespace(k=K, distortion_model='fisheye62', d=[0.1] * 6))


def test_depth_in_another_frame_or_size_is_refused_naming_the_aligned_topic(tmp_path):
    """A RealSense's unaligned depth (its own optical frame, its own size) is refused, and the reason names the
    aligned topic to subscribe to."""
    from bagmaker import make_bag

    from p2r_ros.io.presets import CAMERA_PRESETS

    rs = CAMERA_PRESETS['realsense'].topics
    with pytest.raises(InputError, match='aligned_depth_to_color.*align_depth.enable'):
        images.check_registered('camera_depth_optical_frame', 'camera_color_optical_frame', '/camera/camera/depth/'
                                'image_rect_raw', rs.color)
    images.check_registered('cam', 'cam', 'd', 'c')
    images.check_registered('', 'cam', 'd', 'c')
    bag = make_bag(tmp_path / 'b', depth_size=(24, 32))
    frames, problems, _ = _read(bag)
    assert all(f.depth is None for f in frames)
    assert any('not registered to colour' in p for p in problems), problems


def test_a_camera_preset_names_the_drivers_topics(tmp_path):
    from p2r_ros.cli.common import add_topic_flags, topics_from
    from p2r_ros.io.presets import CAMERA_PRESETS
    import argparse

    p = argparse.ArgumentParser()
    add_topic_flags(p)
    t = topics_from(p.parse_args(['--camera', 'realsense']))
    assert t.color == '/camera/camera/color/image_raw' and t.depth.endswith('aligned_depth_to_color/image_raw')
    assert topics_from(p.parse_args([])).color == '/camera/color/image_raw'
    # A bag recorded in RealSense's layout (compressed) is read with the preset alone.
    packed = compress_bag(BAGS / 'drawer-open-v3' / 'rollout_000', tmp_path / 'rs',
                          out_topics=CAMERA_PRESETS['realsense'].topics)
    frames, problems, topics = _read(packed, **{k: getattr(CAMERA_PRESETS['realsense'].topics, k)
                                               for k in ('color', 'depth', 'camera_info', 'agent_mask')})
    assert topics.depth == '/camera/camera/aligned_depth_to_color/image_raw/compressedDepth'
    assert len(frames) == 51 and all(f.depth is not None for f in frames), problems


def test_p2r_sim_transcode_writes_a_realsense_recording_that_the_preset_reads(tmp_path):
    from p2r_ros.cli.sim import main
    from p2r_ros.io.bag import BagFrameReader
    from p2r_ros.io.presets import CAMERA_PRESETS

    src = BAGS / 'drawer-open-v3' / 'rollout_000'
    assert main(['transcode', str(src), str(tmp_path / 'rs'), '--layout', 'realsense',
                 '--lens', 'plumb_bob:-0.15,0.05,0.0005,-0.0005,0']) == 0
    with BagFrameReader(tmp_path / 'rs', CAMERA_PRESETS['realsense'].topics) as r:
        frames = list(r.frames())
    assert r.topics.color == '/camera/camera/color/image_raw/compressed' and not r.problems, r.problems
    assert len(frames) == 51 and all(f.depth is not None for f in frames)
    assert main(['transcode', str(src), str(tmp_path / 'bad'), '--lens', 'plumb_bob:0.1']) == 2


def test_the_size_of_a_compressed_image_is_read_from_its_header_without_decoding():
    from p2r_ros.io.transcode import jpeg_message

    rgb = _textured(96, 128)
    assert images.encoded_size(jpeg_message(rgb)[1]) == (96, 128)
    fmt, data = images.compressed_depth_message(np.ones((40, 50), np.float32))
    assert images.encoded_size(data[images.COMPRESSED_DEPTH_HEADER.size:]) == (40, 50)
    assert images.encoded_size(b'not an image') == (0, 0)


def test_a_huge_compressed_frame_is_refused_by_its_header_before_any_decoding():
    """A 12-megapixel jpeg on the executor thread: its SOF header says so, and it is refused (counted, named) without
    being decoded."""
    import struct

    from test_live import Sink

    from p2r_ros.live import LivePipeline

    # The JPEG markers of a 4000x3000 image, and nothing else: decoding it would fail, reading its size does not.
    fake = b'\xff\xd8' + b'\xff\xe0' + struct.pack('>H', 16) + b'JFIF\0' + bytes(9) + \
        b'\xff\xc0' + struct.pack('>HBHHB', 17, 8, 3000, 4000, 3) + bytes(9) + b'\xff\xd9'
    assert images.encoded_size(fake) == (3000, 4000)
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0), frame_id='cam'),
                          format='jpeg', data=fake)
    p = LivePipeline({'color_transport': 'compressed'}, sink=Sink(), threaded=False)
    try:
        p.push_compressed('color', msg)
        assert p.counters.rejected['size'] == 1 and p.counters.frames_paired == 0
    finally:
        p.close()
