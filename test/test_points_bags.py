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
    # to the motion selection, whose points the arm dragged (docs/benchmark_findings.md). The departure
    # check keeps the door's points instead (below); it is off by default.
    'door-open-v3': 'the door is lost while the arm swings it: fallback to the motion selection',
    # The button moves 5 px, under the gripper: no rigid motion is seen, and the depth never shows its cap
    # leaving (the gripper covers it while it moves) (docs/benchmark_findings.md).
    'button-press-topdown-v3': 'the button moves a few pixels under the gripper: no rigid motion, no departure',
}


@pytest.mark.slow
@pytest.mark.parametrize('task', [
    pytest.param(t, marks=pytest.mark.xfail(reason=MISSES[t], strict=True)) if t in MISSES else t
    for t in ('drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3', 'kitchen/slide-cabinet')])
def test_kept_demo_points_lie_on_the_moved_body(task):
    _check_precision(task, scorer_config())


@pytest.mark.slow
@pytest.mark.parametrize('task', [
    pytest.param(t, marks=pytest.mark.xfail(reason=MISSES[t], strict=True)) if t == 'button-press-topdown-v3' else t
    for t in ('drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3', 'kitchen/slide-cabinet')])
def test_with_the_departure_check_the_kept_points_lie_on_the_moved_body(task):
    _check_precision(task, scorer_config(departure_check=True))


def _check_precision(task, cfg):
    frames, truth = _load(BAGS / task / 'demo_00')
    sel = select_seeds(frames, cfg)
    kept = sel.seeds[sel.keep]
    assert len(kept) >= 3
    on_moved = np.isin(truth.body_at(kept), truth.moved_bodies)
    assert on_moved.mean() >= 0.8, f'{on_moved.sum()} of {len(kept)} kept points on the moved body; {sel.counts}'


@pytest.mark.slow
def test_points_bench_says_why_each_point_off_the_moved_body_was_kept():
    from p2r_ros.bench.points import evaluate_demo, format_table, summarize

    cfg = scorer_config()  # the motion selection's fallback: the arm's dragged table points
    d = evaluate_demo(BAGS / 'button-press-topdown-v3' / 'demo_00', [], cfg)
    sel = d['selection']
    on_moved = round(sel['precision'] * sel['kept'])
    assert sum(sel['off_moved'].values()) == sel['kept'] - on_moved > 0
    assert sel['off_moved']['covered_dragged'] + sel['off_moved']['dragged'] > 0, sel['off_moved']
    table = format_table(summarize({'tasks': [{'task': 'button', 'demos': [d]}]}), 'bags')
    assert 'on the agent / dragged, covered / dragged / other' in table
