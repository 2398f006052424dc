"""p2r-bench gap (p2r_ros.bench.gap): its 'ours' variant is the pipeline itself."""

from __future__ import annotations

import numpy as np
from conftest import BAGS

from p2r_ros.bench.gap import VARIANTS, _selection
from p2r_ros.bench.points import _load
from p2r_ros.config import scorer_config
from p2r_ros.core import EpisodeScorer
from p2r_ros.core.demo import demo_from_selection, select_seeds
from p2r_ros.io.bag import read_frames


def test_ours_is_the_pipeline():
    frames, truth = _load(BAGS / 'drawer-open-v3' / 'demo_00')
    cfg = scorer_config(point_dims='2d')
    sel = select_seeds(frames, cfg)
    assert sel.group is not None and (sel.group >= 0).any()  # the drawer is kept as an object
    ours = demo_from_selection(frames, _selection(sel, truth, cfg, VARIANTS['ours']), cfg, use_3d=False)
    pipeline = demo_from_selection(frames, sel, cfg, use_3d=False)  # prepare_demo's, on the same selection
    np.testing.assert_array_equal(ours.groups, pipeline.groups)
    rollout = read_frames(BAGS / 'drawer-open-v3' / 'rollout_000')
    assert EpisodeScorer(ours, cfg).score(rollout).rewards.tolist() == \
        EpisodeScorer(pipeline, cfg).score(rollout).rewards.tolist()
    true = _selection(sel, truth, cfg, VARIANTS['true_selection'])
    assert np.isin(truth.body_at(sel.seeds[true.keep]), truth.moved_bodies).all()
    assert true.group is None  # as the oracle's points
