"""Franka Kitchen: the environment by our task names, the scripted experts, and the recorder's kitchen bags."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from p2r_ros.sim.kitchen import EXPERTS, KITCHEN_TASKS, kitchen_policy, make_expert, make_kitchen_env, run_expert


@pytest.mark.parametrize('task', sorted(EXPERTS))
def test_the_experts_complete_their_task_on_a_fixed_seed(task):
    done, steps = run_expert(task, 3)
    assert done and steps < 280, steps


def test_unknown_tasks_and_tasks_without_an_expert_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown Franka Kitchen task 'oven'; choose from microwave"):
        make_kitchen_env('oven')
    assert set(KITCHEN_TASKS) >= {'microwave', 'kettle', 'slide-cabinet', 'hinge-cabinet'}
    with pytest.raises(ValueError, match="no scripted expert for the kitchen task 'hinge-cabinet' yet; there is one "
                                         'for: microwave, slide-cabinet'):
        make_expert('hinge-cabinet', None)
    with pytest.raises(ValueError, match="unknown policy mode 'lazy'"):
        kitchen_policy('microwave', 'lazy', {}, np.random.default_rng(0), None)


def _record(tmp_path, name, **spec):
    bag = tmp_path / name
    args = {'env': 'kitchen', 'task': 'microwave', 'out': str(bag), 'seed': 5, 'width': 96, 'height': 96,
            'stride': 4, 'max_steps': 200, 'camera': 'front', **spec}
    code = ('import json; from p2r_ros.sim.recorder import EpisodeSpec, record_episode; '
            f'print(json.dumps(record_episode(EpisodeSpec(**{args!r}))))')
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return bag, json.loads(res.stdout.strip().splitlines()[-1])


def test_a_kitchen_demo_bag_is_read_by_every_reader_and_its_door_points_turn_with_the_hinge(tmp_path):
    """The microwave expert's bag: frames with depth and camera_info, actions and observations, and the truth; the
    door's true tracks are where its points go when turned about the hinge by the angle the observation holds."""
    from p2r_ros.io.bag import read_arrays, read_frames
    from p2r_ros.sim.recorder import ACTION_TOPIC, OBSERVATION_TOPIC
    from p2r_ros.sim.truth import read_truth

    bag, summary = _record(tmp_path, 'demo')
    assert summary['env'] == 'kitchen' and summary['success'] and summary['action_dim'] == 9
    door = summary['bodies'].index('microdoorroot')
    assert summary['moved_bodies'] == [door]
    frames = read_frames(bag)
    assert len(frames) == summary['frames'] == 51
    assert frames[0].rgb.shape == (96, 96, 3) and np.isfinite(frames[0].depth).mean() > 0.9 and frames[0].K is not None
    _, actions = read_arrays(bag, ACTION_TOPIC)
    obs_t, obs = read_arrays(bag, OBSERVATION_TOPIC)
    assert actions.shape == (200, 9) and obs.shape == (201, summary['observation_dim'])
    truth = read_truth(bag)
    ys, xs = np.nonzero(truth.segmentation[0].astype(int) - 1 == door)
    assert len(xs) > 30, 'the door is in view'
    pts = np.stack([xs, ys], 1)[:: max(1, len(xs) // 40)].astype(np.float64)
    tt = truth.tracks(pts)
    # The hinge (joint ``microwave``, a vertical axis through the door's root) turned by the observed angle.
    hinge_angle = obs[-1, 18 + 22 - 9]  # robot qpos 9 and qvel 9, then the objects' qpos: the microwave's is qpos 22
    assert hinge_angle < -0.45, hinge_angle
    body, local = truth.surface_points(pts)
    c, s = np.cos(hinge_angle), np.sin(hinge_angle)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    world0 = np.einsum('ij,nj->ni', truth.body_rot[0][door], local) + truth.body_pos[0][door]
    root = truth.body_pos[0][door]
    world1 = (world0 - root) @ turn.T + root
    cam = (world1 - truth.cam_t) @ truth.cam_R
    uv = np.stack([truth.K[0, 0] * cam[:, 0] / cam[:, 2] + truth.K[0, 2],
                   truth.K[1, 1] * cam[:, 1] / cam[:, 2] + truth.K[1, 2]], 1)
    ok = np.isfinite(tt.tracks[-1]).all(1)
    assert ok.mean() > 0.9
    err = np.linalg.norm(tt.tracks[-1][ok] - uv[ok], axis=1)
    moved = np.linalg.norm(tt.tracks[-1][ok] - pts[ok], axis=1)
    assert np.median(moved) > 3.0, 'the door points move in the image'
    assert np.median(err) < 0.5, (np.median(err), np.median(moved))


@pytest.mark.slow
def test_kitchen_modes_fail_where_they_should(tmp_path):
    """A rollout that stops early fails; one aimed beside the handle fails; the random arm fails."""
    for mode, params in (('stop_after', {'k': 30}), ('offset_target', {'offset': [0.0, 0.0, 0.08]}), ('random', {})):
        _, summary = _record(tmp_path, mode, mode=mode, params=params, seed=11)
        assert not summary['ever_success'], (mode, summary['env_return'])


def test_the_default_ranks_the_bundled_kitchen_successes_above_its_failures():
    """``bags/kitchen/slide-cabinet``: a demo and four rollouts (two succeed), replayed like the Meta-World bags."""
    from conftest import BAGS, bag_summary

    from p2r_ros.bench.quality import evaluate_task

    task = BAGS / 'kitchen' / 'slide-cabinet'
    outcomes = [bag_summary(p)['success'] for p in sorted(task.glob('rollout_*'))]
    assert sorted(outcomes) == [False, False, True, True]
    res = evaluate_task(str(task), ('p2r',))
    assert res['methods']['p2r']['failed'] == 0
    assert res['methods']['p2r']['all']['ap'] == 1.0


def test_the_cli_refuses_a_kitchen_camera_or_task_it_does_not_have_in_one_line(tmp_path):
    cases = ((['--task', 'microwave', '--camera', 'corner3'], "unknown kitchen camera 'corner3'; choose from front"),
             (['--task', 'hinge-cabinet'], 'no kitchen expert for hinge-cabinet; the kitchen tasks are'))
    for extra, says in cases:
        res = subprocess.run([sys.executable, '-m', 'p2r_ros.cli.sim', 'record', '--env', 'kitchen', '--out',
                              str(tmp_path / 'x'), *extra], capture_output=True, text=True, timeout=120)
        assert res.returncode != 0 and says in res.stderr and 'Traceback' not in res.stderr, res.stderr[-800:]
