"""The default point selection on the bundled bags, judged by the recorder's ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import BAGS

from p2r_ros.bench.points import _load
from p2r_ros.config import scorer_config
from p2r_ros.core.demo import select_seeds

MISSES = {
    # The rigid selection finds the door, but its motion loses the door while the arm swings it open
    # (a few frames, mostly covered): the demo played backward disagrees, and the selection falls back
    # to the motion selection, whose points the arm dragged (docs/benchmark_findings.md).
    'door-open-v3': 'the door is lost while the arm swings it: fallback to the motion selection',
    # The button moves 5 px, under the gripper: no rigid motion is seen (docs/benchmark_findings.md).
    'button-press-topdown-v3': 'the button moves a few pixels under the gripper: no rigid motion is found',
}


@pytest.mark.slow
@pytest.mark.parametrize('task', [
    pytest.param(t, marks=pytest.mark.xfail(reason=MISSES[t], strict=True)) if t in MISSES else t
    for t in ('drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3')])
def test_kept_demo_points_lie_on_the_moved_body(task):
    frames, truth = _load(BAGS / task / 'demo_00')
    sel = select_seeds(frames, scorer_config())
    kept = sel.seeds[sel.keep]
    assert len(kept) >= 3
    on_moved = np.isin(truth.body_at(kept), truth.moved_bodies)
    assert on_moved.mean() >= 0.8, f'{on_moved.sum()} of {len(kept)} kept points on the moved body; {sel.counts}'
