"""The sim recorder: `p2r-sim dataset` for one task and 4 episodes, read back."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from p2r_ros.io.bag import read_frames, read_scalars
from p2r_ros.sim.dataset import read_summary
from p2r_ros.sim.policies import MODES, make_policy


@pytest.mark.slow
def test_dataset_one_task_four_episodes(tmp_path):
    out = tmp_path / 'ds'
    cmd = [sys.executable, '-m', 'p2r_ros.cli.sim', 'dataset', '--tasks', 'drawer-open-v3', '--episodes', '4',
           '--out', str(out), '--workers', '2', '--stride', '5', '--size', '64', '--max-steps', '120']
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    index = json.loads((out / 'index.json').read_text())
    assert len(index['episodes']) == 5 and index['generation_seconds'] > 0
    demo = read_summary(out / 'drawer-open-v3' / 'demo_00')
    assert demo['mode'] == 'expert' and demo['success'] and demo['role'] == 'demo'
    modes = [read_summary(out / 'drawer-open-v3' / f'rollout_{i:03d}')['mode'] for i in range(4)]
    assert modes == ['expert', 'stop_after', 'offset_target', 'noisy']
    hard = read_summary(out / 'drawer-open-v3' / 'rollout_002')
    assert hard['hard'] and len(hard['params']['offset']) == 3
    frames = read_frames(out / 'drawer-open-v3' / 'rollout_001')
    assert len(frames) == 120 // 5 + 1 and frames[0].rgb.shape == (64, 64, 3)
    assert len(read_scalars(out / 'drawer-open-v3' / 'rollout_001', '/sim/reward')) == 120
    # Resumable: a second run records nothing.
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and '5 episodes already recorded, 0 to record' in res.stdout


def test_every_mode_has_a_policy():
    import numpy as np

    from p2r_ros.sim.recorder import _make_env

    env = _make_env('window-open-v3', 1)
    obs, _ = env.reset()
    rng = np.random.default_rng(0)
    params = {'noisy': {'sigma': 0.3}, 'stop_after': {'k': 3}, 'stop_short': {'k': 3},
              'offset_target': {'offset': [0.05, 0, 0]}}
    for mode in MODES:
        action = make_policy('window-open-v3', mode, params.get(mode, {}), rng, env)(obs, 0)
        assert action.shape == (4,) and np.all(np.abs(action) <= 1.0 + 1e-6)


def test_the_bag_holds_each_steps_action_and_observation_and_replaying_the_actions_gives_the_observations(tmp_path):
    """``/sim/action`` and ``/sim/observation`` (behaviour cloning's data) round-trip: the recorded actions, replayed
    in a fresh environment of the same seed, give the recorded observations, and every other reader ignores them."""
    import numpy as np

    from p2r_ros.io.bag import read_arrays
    from p2r_ros.sim.recorder import ACTION_TOPIC, OBSERVATION_TOPIC, _make_env

    bag = tmp_path / 'ep'
    code = ('from p2r_ros.sim.recorder import EpisodeSpec, record_episode; '
            f'record_episode(EpisodeSpec(task="drawer-open-v3", out={str(bag)!r}, seed=4, mode="noisy", '
            'params={"sigma": 0.2}, width=32, height=32, stride=10, max_steps=30))')
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    t_act, actions = read_arrays(bag, ACTION_TOPIC)
    t_obs, obs = read_arrays(bag, OBSERVATION_TOPIC)
    summary = read_summary(bag)
    assert actions.shape == (30, summary['action_dim']) == (30, 4)
    assert obs.shape == (31, summary['observation_dim'])
    np.testing.assert_array_equal(t_obs[:30], t_act)  # an action is stamped with the state it was chosen on
    assert (np.diff(t_obs) > 0).all()
    env = _make_env('drawer-open-v3', 4)
    o, _ = env.reset()
    replayed = [o]
    for a in actions:
        o, *_ = env.step(a)
        replayed.append(o)
    np.testing.assert_allclose(np.array(replayed, np.float32), obs, atol=1e-4)
    assert len(read_frames(bag)) == 4 and len(read_scalars(bag, '/sim/reward')) == 30
    assert read_arrays(bag, '/no/such/topic')[1].shape == (0, 0) and read_scalars(bag, '/no/such/topic') == []
