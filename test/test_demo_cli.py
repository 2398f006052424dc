"""`p2r-demo prepare` from a bag and from a video; the prepared demo loads fast and scores the same."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import BAGS
from synthetic import episode

from p2r_ros.cli.demo import main as demo_main
from p2r_ros.config import scorer_config
from p2r_ros.core import EpisodeScorer, load_demo_npz
from p2r_ros.io.bag import read_frames, source_hash
from p2r_ros.io.demo_source import load_demo
from p2r_ros.io.video import write_video


@pytest.mark.slow
def test_prepare_from_bag(tmp_path, capsys):
    bag = BAGS / 'door-open-v3' / 'demo_00'
    out = tmp_path / 'door.npz'
    assert demo_main(['prepare', str(bag), '-o', str(out), '--set', 'point_dims=auto']) == 0
    report = json.loads(capsys.readouterr().out.splitlines()[0])
    assert report['points'] > 0 and report['dims'] == 3
    demo = load_demo_npz(out)
    assert demo.metadata['source']['sha256'] == source_hash(bag)
    assert demo.metadata['params']['grid_size'] == scorer_config().grid_size
    preview = out.with_suffix('.png')
    assert preview.stat().st_size > 1000
    # The prepared demo scores exactly like preparing it on the fly.
    frames = read_frames(BAGS / 'door-open-v3' / 'rollout_000')
    cfg = scorer_config(point_dims='auto')
    a = EpisodeScorer(demo, cfg).score(frames)
    b = EpisodeScorer(load_demo(bag, cfg), cfg).score(frames)
    assert np.array_equal(a.rewards, b.rewards)


def test_prepare_from_video_is_2d(tmp_path, capsys):
    frames, _ = episode((30.0, 40.0), (80.0, 50.0), n=16, agent_mask=False)
    video = write_video(tmp_path / 'demo.avi', [f.rgb for f in frames])
    out = tmp_path / 'video.npz'
    assert demo_main(['prepare', str(video), '-o', str(out)]) == 0
    demo = load_demo_npz(out)
    assert demo.metadata['dims'] == 2 and demo.metadata['source']['kind'] == 'video' and not demo.has_3d
    assert demo.num_points > 0


def test_prepare_reports_bad_input_in_one_line(tmp_path, capsys):
    assert demo_main(['prepare', str(tmp_path / 'missing'), '-o', str(tmp_path / 'x.npz')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'does not exist' in err[0]


def test_set_reads_yaml_scalars_but_off_and_on_stay_words():
    from p2r_ros.cli.common import parse_overrides

    values = parse_overrides(['view_warp=off', 'rigid_filter=false', 'grid_size=20', 'matcher=sift', 'x=On'])
    assert values == {'view_warp': 'off', 'rigid_filter': False, 'grid_size': 20, 'matcher': 'sift', 'x': 'On'}
