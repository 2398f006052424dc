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
    # to the motion selection, whose points the arm dragged (docs/benchmark_findings.md). Drawn again
    # (rigid_draws, below) or with the departure check (below), the door's points are kept; both are off.
    'door-open-v3': 'the door is lost while the arm swings it: fallback to the motion selection',
    # The button moves 5 px, under the gripper: no rigid motion is seen, and the selection falls back to the
    # motion selection. The depth shows its cap leaving where the gripper leaves it in view: the departure
    # check seeds it densely there and keeps its points (below; docs/benchmark_findings.md).
    'button-press-topdown-v3': 'the button moves a few pixels under the gripper: no rigid motion',
}


@pytest.mark.slow
@pytest.mark.parametrize('task', [
    pytest.param(t, marks=pytest.mark.xfail(reason=MISSES[t], strict=True)) if t in MISSES else t
    for t in ('drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3', 'kitchen/slide-cabinet')])
def test_kept_demo_points_lie_on_the_moved_body(task):
    _check_precision(task, scorer_config())


@pytest.mark.slow
@pytest.mark.parametrize('task', ['drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3', 'kitchen/slide-cabinet'])
def test_with_the_departure_check_the_kept_points_lie_on_the_moved_body(task):
    _check_precision(task, scorer_config(departure_check=True))


@pytest.mark.slow
def test_the_departure_check_seeds_a_part_that_moves_a_few_pixels_under_the_gripper():
    """The button's cap moves 5 px, under the gripper: its brightness changes lie within the agent's reach and seed
    nothing there, but the depth shows its surface leaving. The departure check seeds it densely and keeps it."""
    from p2r_ros.core.demo import changed_region, departed_region

    frames, truth = _load(BAGS / 'button-press-topdown-v3' / 'demo_00')
    cfg = scorer_config(departure_check=True)
    cap = np.isin(truth.segmentation[0].astype(int) - 1, truth.moved_bodies)
    departed = departed_region(frames, cfg)
    assert departed.sum() >= 0.5 * cap.sum() and (departed & cap).sum() >= 0.9 * departed.sum()
    assert (changed_region(frames, cfg) & cap).sum() < 0.1 * cap.sum()  # why the dense seeds missed it before
    sel = select_seeds(frames, cfg)
    assert sel.counts['departed_seeds'] > 0 and sel.counts['departure_selection'] == 1
    assert np.isin(truth.body_at(sel.seeds[sel.keep]), truth.moved_bodies).all(), sel.counts


def _check_precision(task, cfg):
    frames, truth = _load(BAGS / task / 'demo_00')
    sel = select_seeds(frames, cfg)
    kept = sel.seeds[sel.keep]
    assert len(kept) >= 3
    on_moved = np.isin(truth.body_at(kept), truth.moved_bodies)
    assert on_moved.mean() >= 0.8, f'{on_moved.sum()} of {len(kept)} kept points on the moved body; {sel.counts}'


@pytest.mark.slow
def test_the_rigid_search_drawn_again_finds_the_door_that_its_first_draw_loses():
    """The first RANSAC draw's motion loses the door while the arm swings it (mostly covered), the demo played
    backward disagrees, and one draw alone falls back on the motion selection's dragged points. Drawn again on the
    same tracks, the search keeps the door."""
    frames, truth = _load(BAGS / 'door-open-v3' / 'demo_00')
    once = select_seeds(frames, scorer_config(rigid_draws=1))
    assert once.counts.get('fallback_motion') == 1 and once.counts['rigid_draws'] == 1, once.counts
    sel = select_seeds(frames, scorer_config(rigid_draws=4))
    assert sel.counts['rigid_draws'] > 1 and 'fallback_motion' not in sel.counts, sel.counts
    kept = sel.seeds[sel.keep]
    assert len(kept) >= 3 and np.isin(truth.body_at(kept), truth.moved_bodies).all(), sel.counts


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
