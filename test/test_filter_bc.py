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
