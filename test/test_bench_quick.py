"""The quality benchmark's plumbing on bags/: success ranks above failure per task (not the figures)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import BAGS, TASKS

from p2r_ros.bench.metrics import average_precision, spearman, success_gap
from p2r_ros.bench.quality import evaluate_task


@pytest.mark.slow
@pytest.mark.parametrize('task', TASKS)
def test_success_ranks_above_failure(task):
    # With four rollouts a task, the 3-D configuration ranks these bags; the 2-D default swaps one pair
    # on button-press and door-open here (docs/benchmark_findings.md: on tier D's 324 rollouts from this
    # camera, 2-D ranks better).
    res = evaluate_task(str(BAGS / task), ('p2r', 'p2r_3d', 'oracle', 'env', 'pixel_mse'))
    assert res['rollouts'] == 4 and res['successes'] == 2 and not res['errors']
    assert res['methods']['p2r_3d']['all']['ap'] == pytest.approx(1.0)
    assert res['methods']['env']['all']['spearman_episode'] == pytest.approx(1.0)
    assert len(res['methods']['p2r']['gap']) == 50


def test_metrics():
    assert average_precision(np.array([3, 2, 1, 0]), np.array([1, 1, 0, 0])) == pytest.approx(1.0)
    assert average_precision(np.array([0, 1, 2, 3]), np.array([1, 1, 0, 0])) == pytest.approx((1 / 3 + 2 / 4) / 2)
    assert average_precision(np.array([1, 1, 1]), np.array([1, 0, 0])) == pytest.approx(1 / 3)
    assert np.isnan(average_precision(np.array([1, 2]), np.array([1, 1])))
    assert spearman(np.arange(5), np.arange(5) ** 2) == pytest.approx(1.0)
    gap = success_gap([np.ones(10), np.zeros(7)], np.array([True, False]))
    assert gap.shape == (50,) and np.all(gap > 0)


@pytest.mark.slow
def test_overrides_apply_under_each_methods_own():
    import json

    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # noqa: E731 (NaN == NaN)
    task = str(BAGS / TASKS[0])
    with_set = evaluate_task(task, ('p2r', 'p2r_motion'), overrides={'point_selection': 'rigid', 'matcher': 'ncc'})
    assert same(with_set['methods']['p2r'], evaluate_task(task, ('p2r_ncc',))['methods']['p2r_ncc'])
    # The method's own parameters win: p2r_motion keeps the motion selection, and takes ncc.
    motion_ncc = evaluate_task(task, ('p2r_motion',), overrides={'matcher': 'ncc'})['methods']['p2r_motion']
    assert same(with_set['methods']['p2r_motion'], motion_ncc)
    assert not same(with_set['methods']['p2r_motion'], with_set['methods']['p2r'])


def test_runs_of_one_tier_merge_method_by_method():
    from p2r_ros.bench.report import merge_results

    def run(methods, seconds):
        return {'A': {'dataset': 'd', 'evaluation_seconds': seconds, 'methods': methods,
                      'tasks': [{'task': 't', 'errors': [], 'methods': {m: {'run': seconds} for m in methods}}]}}

    tiers, sources = merge_results([('old.json', run(['p2r', 'oracle'], 1)), ('new.json', run(['p2r', 'env'], 2))])
    assert tiers['A']['tasks'][0]['methods'] == {'p2r': {'run': 2}, 'oracle': {'run': 1}, 'env': {'run': 2}}
    assert tiers['A']['methods'] == ['p2r', 'oracle', 'env']  # the report's tables list every run's methods
    assert tiers['A']['evaluation_seconds'] == 3
    assert sources['A'] == ['`old.json`: oracle, p2r', '`new.json`: env, p2r']
