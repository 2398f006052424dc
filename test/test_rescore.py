"""p2r-rescore on the bundled bags: rows, ranks, workers, Ray, a truncated bag, reward bags."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from bagmaker import truncate_bag
from conftest import BAGS, TASKS, bag_summary

from p2r_ros.cli.rescore import main as rescore_main


def _read(path: Path) -> list[dict]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _run(tmp, *args) -> int:
    return rescore_main(['--demo', str(args[0]), '--out', str(tmp), *map(str, args[1:])])


@pytest.fixture(scope='module')
def results(tmp_path_factory):
    out = {}
    for task in TASKS:
        d = tmp_path_factory.mktemp(task)
        # 3-D points: the configuration that ranks these four-rollout bags (see test_bench_quick).
        rc = _run(d, BAGS / task / 'demo_00', *sorted((BAGS / task).glob('rollout_*')), '--top-k', 2,
                  '--write-bags', '--set', 'point_dims=auto', '--no-plots' if task != TASKS[0] else '--keep-going')
        assert rc == 0
        out[task] = d
    return out


def test_rows_and_ranks(results):
    for task, d in results.items():
        summary = _read(d / 'summary.csv')
        rewards = _read(d / 'rewards.csv')
        assert list(summary[0]) == ['episode', 'path', 'frames', 'return', 'rank', 'sim_return', 'sim_success']
        assert [int(r['rank']) for r in summary] == [1, 2, 3, 4]
        returns = [float(r['return']) for r in summary]
        assert returns == sorted(returns, reverse=True)
        for s in summary:
            rows = [r for r in rewards if r['episode'] == s['episode']]
            assert len(rows) == int(s['frames']) == bag_summary(Path(s['path']))['frames']
            assert [int(r['step']) for r in rows] == list(range(len(rows)))
            mean = sum(float(r['reward']) for r in rows) / len(rows)
            assert mean == pytest.approx(float(s['return']), rel=1e-9)
        top = (d / 'top_k.txt').read_text().split()
        assert top == [s['path'] for s in summary[:2]]


@pytest.mark.parametrize('task', TASKS)
def test_successful_rollouts_rank_above_failed(results, task):
    summary = _read(results[task] / 'summary.csv')
    ranks_ok = [int(r['rank']) for r in summary if r['sim_success'] == 'True']
    ranks_bad = [int(r['rank']) for r in summary if r['sim_success'] == 'False']
    assert ranks_ok and ranks_bad
    assert max(ranks_ok) < min(ranks_bad), summary


def test_plots_written(results):
    plots = results[TASKS[0]] / 'plots'
    assert (plots / 'rewards.png').stat().st_size > 1000
    assert len(list(plots.glob('rollout_*.png'))) == 4


def test_reward_bags_reread_by_mcap(results):
    from mcap_ros2.reader import read_ros2_messages

    d = results[TASKS[0]]
    summary = {r['episode']: r for r in _read(d / 'summary.csv')}
    for ep, row in summary.items():
        bag = d / 'bags' / ep
        vals = [m.ros_msg.data for m in read_ros2_messages(str(next(bag.glob('*.mcap'))))
                if m.channel.topic == '/p2r/reward']
        ret = [m.ros_msg.data for m in read_ros2_messages(str(next(bag.glob('*.mcap'))))
               if m.channel.topic == '/p2r/episode_return']
        assert len(vals) == int(row['frames'])
        assert ret[0] == pytest.approx(float(row['return']), abs=1e-6)


@pytest.mark.slow
def test_two_workers_equal_one(tmp_path):
    task = BAGS / TASKS[1]
    assert _run(tmp_path / 'w1', task / 'demo_00', task, '--no-plots', '--workers', 1) == 0
    assert _run(tmp_path / 'w2', task / 'demo_00', task, '--no-plots', '--workers', 2) == 0
    a, b = _read(tmp_path / 'w1' / 'summary.csv'), _read(tmp_path / 'w2' / 'summary.csv')
    assert a == b
    key = lambda r: (r['episode'], int(r['step']))  # noqa: E731
    assert sorted(_read(tmp_path / 'w1' / 'rewards.csv'), key=key) == sorted(_read(tmp_path / 'w2' / 'rewards.csv'), key=key)


def test_truncated_bag_is_reported_and_skipped(tmp_path, capsys):
    episodes = tmp_path / 'episodes'
    task = BAGS / TASKS[0]
    for name in ('rollout_000', 'rollout_001'):
        shutil.copytree(task / name, episodes / name)
    truncate_bag(task / 'rollout_002', episodes / 'rollout_002', 0.5)
    rc = _run(tmp_path / 'out', task / 'demo_00', episodes, '--no-plots')
    err = capsys.readouterr().err
    assert rc == 1
    assert 'rollout_002' in err and 'truncated or corrupt' in err
    summary = _read(tmp_path / 'out' / 'summary.csv')
    assert sorted(r['episode'] for r in summary) == ['rollout_000', 'rollout_001']
    assert _run(tmp_path / 'out2', task / 'demo_00', episodes, '--no-plots', '--keep-going') == 0


def test_missing_demo_is_one_line_error(tmp_path, capsys):
    rc = _run(tmp_path, tmp_path / 'nope.npz', BAGS / TASKS[0])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and 'does not exist' in err[0]


def test_config_file_is_the_nodes_yaml(tmp_path):
    cfg = Path(__file__).resolve().parents[1] / 'config' / 'p2r_reward.yaml'
    task = BAGS / TASKS[0]
    assert _run(tmp_path / 'a', task / 'demo_00', task / 'rollout_000', '--no-plots', '--config', cfg) == 0
    assert _run(tmp_path / 'b', task / 'demo_00', task / 'rollout_000', '--no-plots', '--set', 'point_dims=auto') == 0
    a, b = _read(tmp_path / 'a' / 'summary.csv'), _read(tmp_path / 'b' / 'summary.csv')
    assert float(a[0]['return']) != float(b[0]['return'])  # 2-D pixels (the YAML's default) vs 3-D metres


@pytest.mark.slow
def test_ray_local_cluster_equals_local_run(tmp_path):
    ray = pytest.importorskip('ray', reason='Ray is an optional extra (installed by the test set-up)')
    task = BAGS / TASKS[2]
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED='0')
    ray_bin = Path(sys.executable).with_name('ray')
    started = subprocess.run([str(ray_bin), 'start', '--head', '--num-cpus', '2', '--include-dashboard=false',
                              '--node-ip-address', '127.0.0.1', '--port', '0', '--disable-usage-stats'],
                             env=env, capture_output=True, text=True, timeout=180)
    assert started.returncode == 0, started.stdout + started.stderr
    try:
        address = next(line.split("'")[1] for line in started.stdout.splitlines()
                       if "ray start --address=" in line)
        assert _run(tmp_path / 'local', task / 'demo_00', task, '--no-plots') == 0
        assert _run(tmp_path / 'ray', task / 'demo_00', task, '--no-plots', '--ray', address) == 0
    finally:
        ray.shutdown()
        subprocess.run([str(ray_bin), 'stop', '--force'], env=env, capture_output=True, timeout=120)
    a, b = _read(tmp_path / 'local' / 'summary.csv'), _read(tmp_path / 'ray' / 'summary.csv')
    assert a == b
