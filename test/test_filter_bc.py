"""Filtered behaviour cloning (``p2r-bench filter-bc``): its pieces, and BC itself on a tiny recorded dataset."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from p2r_ros.bench.filter_bc import Recipe, bc_pairs, rollout_success, top_k, train_policy, wilson


def test_wilson_interval_has_the_textbook_values():
    lo, hi = wilson(10, 50)  # p = 0.2
    assert lo == pytest.approx(0.1124, abs=1e-4) and hi == pytest.approx(0.3304, abs=1e-4)
    assert wilson(0, 50)[0] == 0.0 and wilson(50, 50)[1] == 1.0
    assert all(np.isnan(wilson(0, 0)))


def test_top_k_takes_the_highest_scores_and_never_an_unscored_episode_first():
    scores = np.array([0.1, np.nan, 3.0, -1.0, 3.0, 2.0])
    assert top_k(scores, 3).tolist() == [2, 4, 5]  # ties in index order
    assert top_k(scores, 6).tolist()[-1] == 1


def test_missing_action_topics_are_refused_with_what_to_do():
    from conftest import BAGS

    from p2r_ros.errors import P2RError

    with pytest.raises(P2RError, match='has no /sim/action / /sim/observation; record it again with p2r-sim'):
        bc_pairs([BAGS / 'drawer-open-v3' / 'rollout_000'])


def _task_run(methods, *, successes=38, seconds=60.0):
    """A filter-bc task entry as ``--json`` writes it, with one cell per method at k = 10."""
    cell = {'success_rate': 0.5, 'ci95': [0.36, 0.64], 'precision': 0.8, 'episodes_chosen': [], 'pairs': 0}
    return {'task': 'drawer-open-v3', 'episodes': 100, 'successes': successes, 'ks': [10], 'eval_episodes': 50,
            'eval_seeds': [900000, 900049], 'max_steps': 150, 'recipe': {'steps': 2000}, 'policies_trained': 1,
            'methods': {m: {'10': dict(cell, success_rate=r)} for m, r in methods.items()},
            'seconds': {'record': 0.0, 'score': seconds / 2, 'bc': seconds / 2, 'total': seconds}}


def test_runs_of_one_task_on_one_dataset_share_a_table_and_other_datasets_are_refused(tmp_path):
    """A method run later on the same dataset joins the earlier run's table (``--from-json`` of both); a run on
    a dataset recorded otherwise is refused with what differs."""
    import json

    from p2r_ros.bench.cli import main
    from p2r_ros.bench.filter_bc import merge_tasks
    from p2r_ros.errors import P2RError

    first, later = _task_run({'p2r': 0.5, 'random': 0.3}), _task_run({'p2r_icp': 0.7})
    (merged,) = merge_tasks([first, later])
    assert list(merged['methods']) == ['p2r', 'random', 'p2r_icp']
    assert merged['methods']['p2r_icp']['10']['success_rate'] == 0.7
    assert merged['seconds']['total'] == 120.0 and merged['policies_trained'] == 2
    assert list(first['methods']) == ['p2r', 'random']  # the inputs are left as they were
    with pytest.raises(P2RError, match=r'two runs of drawer-open-v3 differ in successes \(38 against 40\)'):
        merge_tasks([first, _task_run({'p2r_icp': 0.7}, successes=40)])
    paths = []
    for i, run in enumerate((first, later)):
        paths.append(tmp_path / f'fbc_{i}.json')
        paths[-1].write_text(json.dumps({'tasks': [run], 'seconds': run['seconds']['total']}))
    out = tmp_path / 'both.md'
    assert main(['filter-bc', '--from-json', *map(str, paths), '--markdown', str(out)]) == 0
    table = out.read_text()
    assert table.count('### drawer-open-v3') == 1 and '| p2r_icp | 0.70' in table


@pytest.mark.slow
def test_a_policy_cloned_from_expert_episodes_beats_one_cloned_from_random_ones(tmp_path):
    code = ('from p2r_ros.sim.recorder import EpisodeSpec, record_episode\n'
            f'for i, mode in enumerate(["expert"] * 4 + ["random"] * 4):\n'
            f'    record_episode(EpisodeSpec(task="drawer-open-v3", out="{tmp_path}/ep%d" % i, seed=50 + i, mode=mode,'
            ' width=32, height=32, stride=150, max_steps=150))\n')
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    from p2r_ros.sim.recorder import _make_env

    env = _make_env('drawer-open-v3', 0)
    wins = {}
    for name, eps in (('expert', range(4)), ('random', range(4, 8))):
        policy = train_policy(*bc_pairs([tmp_path / f'ep{i}' for i in eps]), Recipe(steps=1500))
        wins[name] = sum(rollout_success(policy, env, 900_000 + s, 150) for s in range(6))
    env.close()
    assert wins['expert'] >= 3 and wins['random'] == 0, wins
