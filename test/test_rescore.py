"""p2r-rescore on the bundled bags: rows, ranks, workers, Ray, a truncated bag, reward bags."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bagmaker import truncate_bag, without_topics
from conftest import BAGS, TASKS, bag_summary

from p2r_ros.cli.rescore import main as rescore_main
from p2r_ros.core.reward import value_order_correlation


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


@pytest.mark.slow
def test_rows_and_ranks(results):
    for task, d in results.items():
        summary = _read(d / 'summary.csv')
        rewards = _read(d / 'rewards.csv')
        assert list(summary[0]) == ['episode', 'path', 'dims', 'frames', 'return', 'rank', 'voc', 'sim_return',
                                    'sim_success']
        assert {r['dims'] for r in summary} == {'3'}
        assert [int(r['rank']) for r in summary] == [1, 2, 3, 4]
        returns = [float(r['return']) for r in summary]
        assert returns == sorted(returns, reverse=True)
        for s in summary:
            rows = [r for r in rewards if r['episode'] == s['episode']]
            assert len(rows) == int(s['frames']) == bag_summary(Path(s['path']))['frames']
            assert [int(r['step']) for r in rows] == list(range(len(rows)))
            mean = sum(float(r['reward']) for r in rows) / len(rows)
            assert mean == pytest.approx(float(s['return']), rel=1e-9)
            voc = value_order_correlation(np.array([float(r['reward']) for r in rows]))
            if np.isnan(voc):  # a constant curve (the stopped drawer, which the object tracker holds still)
                assert s['voc'] == '' and len({r['reward'] for r in rows}) == 1, s
            else:
                assert float(s['voc']) == pytest.approx(voc, abs=1e-4) and -1.0 <= voc <= 1.0
        top = (d / 'top_k.txt').read_text().split()
        assert top == [s['path'] for s in summary[:2]]


@pytest.mark.slow
@pytest.mark.parametrize('task', TASKS)
def test_successful_rollouts_rank_above_failed(results, task):
    summary = _read(results[task] / 'summary.csv')
    ranks_ok = [int(r['rank']) for r in summary if r['sim_success'] == 'True']
    ranks_bad = [int(r['rank']) for r in summary if r['sim_success'] == 'False']
    assert ranks_ok and ranks_bad
    assert max(ranks_ok) < min(ranks_bad), summary


@pytest.mark.slow
def test_plots_written(results):
    plots = results[TASKS[0]] / 'plots'
    assert (plots / 'rewards.png').stat().st_size > 1000
    assert len(list(plots.glob('rollout_*.png'))) == 4


@pytest.mark.slow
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
def test_two_workers_equal_one(tmp_path, demo_npz):
    task = BAGS / TASKS[0]
    assert _run(tmp_path / 'w1', demo_npz, task, '--no-plots', '--workers', 1) == 0
    assert _run(tmp_path / 'w2', demo_npz, task, '--no-plots', '--workers', 2) == 0
    a, b = _read(tmp_path / 'w1' / 'summary.csv'), _read(tmp_path / 'w2' / 'summary.csv')
    assert a == b
    key = lambda r: (r['episode'], int(r['step']))  # noqa: E731
    assert sorted(_read(tmp_path / 'w1' / 'rewards.csv'), key=key) == sorted(_read(tmp_path / 'w2' / 'rewards.csv'), key=key)


@pytest.mark.slow
def test_a_truncated_bag_is_scored_up_to_the_cut_and_says_so(tmp_path, capsys):
    episodes = tmp_path / 'episodes'
    task = BAGS / TASKS[0]
    for name in ('rollout_000', 'rollout_001'):
        shutil.copytree(task / name, episodes / name)
    truncate_bag(task / 'rollout_002', episodes / 'rollout_002', 0.5)
    rc = _run(tmp_path / 'out', task / 'demo_00', episodes, '--no-plots')
    err = capsys.readouterr().err
    assert rc == 0
    assert 'rollout_002: truncated or corrupt after' in err and 'the frames before the cut are read' in err, err
    summary = {r['episode']: r for r in _read(tmp_path / 'out' / 'summary.csv')}
    assert sorted(summary) == ['rollout_000', 'rollout_001', 'rollout_002']
    frames = int(summary['rollout_002']['frames'])
    assert 10 < frames < bag_summary(task / 'rollout_002')['frames']  # the frames before the cut: about half
    rows = [r for r in _read(tmp_path / 'out' / 'rewards.csv') if r['episode'] == 'rollout_002']
    assert len(rows) == frames


def test_missing_demo_is_one_line_error(tmp_path, capsys):
    rc = _run(tmp_path, tmp_path / 'nope.npz', BAGS / TASKS[0])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and 'does not exist' in err[0]


@pytest.mark.slow
def test_config_file_is_the_nodes_yaml(tmp_path):
    cfg = Path(__file__).resolve().parents[1] / 'config' / 'p2r_reward.yaml'
    task = BAGS / TASKS[0]
    assert _run(tmp_path / 'a', task / 'demo_00', task / 'rollout_000', '--no-plots', '--config', cfg) == 0
    assert _run(tmp_path / 'b', task / 'demo_00', task / 'rollout_000', '--no-plots', '--set', 'point_dims=auto') == 0
    a, b = _read(tmp_path / 'a' / 'summary.csv'), _read(tmp_path / 'b' / 'summary.csv')
    assert float(a[0]['return']) != float(b[0]['return'])  # 2-D pixels (the YAML's default) vs 3-D metres


@pytest.mark.slow
def test_ray_local_cluster_equals_local_run(tmp_path, demo_npz):
    ray = pytest.importorskip('ray', reason='Ray is an optional extra (installed by the test set-up)')
    task = BAGS / TASKS[0]
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED='0')
    ray_bin = Path(sys.executable).with_name('ray')
    started = subprocess.run([str(ray_bin), 'start', '--head', '--num-cpus', '2', '--include-dashboard=false',
                              '--node-ip-address', '127.0.0.1', '--port', '0', '--disable-usage-stats'],
                             env=env, capture_output=True, text=True, timeout=180)
    assert started.returncode == 0, started.stdout + started.stderr
    try:
        address = next(line.split("'")[1] for line in started.stdout.splitlines()
                       if "ray start --address=" in line)
        assert _run(tmp_path / 'local', demo_npz, task, '--no-plots') == 0
        assert _run(tmp_path / 'ray', demo_npz, task, '--no-plots', '--ray', address) == 0
    finally:
        ray.shutdown()
        subprocess.run([str(ray_bin), 'stop', '--force'], env=env, capture_output=True, timeout=120)
    a, b = _read(tmp_path / 'local' / 'summary.csv'), _read(tmp_path / 'ray' / 'summary.csv')
    assert a == b


def test_paths_without_a_bag_are_reported_and_every_bag_is_scored(tmp_path, demo_npz, capsys):
    task = BAGS / TASKS[0]
    (tmp_path / 'rollout_009').write_bytes(b'')  # a zero-byte file
    (tmp_path / 'rollout_010').mkdir()  # a folder without metadata.yaml (and no .mcap)
    (tmp_path / 'rollout_011.mcap').write_bytes(b'')  # a zero-byte .mcap
    args = [demo_npz, task / 'rollout_000', tmp_path / 'rollout_009', tmp_path / 'rollout_010',
            tmp_path / 'rollout_011.mcap', task / 'rollout_001', '--no-plots']
    assert _run(tmp_path / 'out', *args) == 1
    err = capsys.readouterr().err
    assert f'{tmp_path / "rollout_009"} is a file but not a rosbag2 bag (0 bytes)' in err
    assert f'{tmp_path / "rollout_010"} is a folder without a rosbag2 bag' in err
    assert 'rollout_011.mcap cannot be opened: the file is empty (0 bytes)' in err and 'does not exist' not in err, err
    assert sorted(r['episode'] for r in _read(tmp_path / 'out' / 'summary.csv')) == ['rollout_000', 'rollout_001']
    errors = json.loads((tmp_path / 'out' / 'errors.json').read_text())
    assert [e['path'] for e in errors] == [str(tmp_path / n) for n in ('rollout_009', 'rollout_010', 'rollout_011.mcap')]
    assert _run(tmp_path / 'out2', *args, '--keep-going') == 0


def test_a_bag_given_three_times_is_scored_once_and_a_bare_mcap_is_read(tmp_path, demo_npz, capsys):
    from p2r_ros.rescore import episode_names

    bag = BAGS / TASKS[0] / 'rollout_000'
    loose = tmp_path / 'loose'
    loose.mkdir()
    shutil.copy(next(bag.glob('*.mcap')), loose / 'take.mcap')
    assert _run(tmp_path / 'out', demo_npz, bag, bag, bag, loose, '--no-plots') == 0
    assert capsys.readouterr().err.count('is given more than once; it is scored once') == 1
    summary = _read(tmp_path / 'out' / 'summary.csv')
    assert sorted(r['episode'] for r in summary) == ['rollout_000', 'take.mcap']
    assert len({r['return'] for r in summary}) == 1  # the same frames
    assert episode_names([bag, bag]) == ['rollout_000', 'rollout_000~2']
    assert episode_names([tmp_path / 'a', tmp_path / 'a' / 'b']) == ['a', 'b']  # not '.'
    assert episode_names([tmp_path / 'x' / 'r', tmp_path / 'y' / 'r', tmp_path / 'y' / 's']) == ['x/r', 'y/r', 's']


def test_episodes_in_other_units_are_ranked_apart_and_said(tmp_path, demo_npz, capsys):
    task = BAGS / TASKS[0]
    episodes = tmp_path / 'episodes'
    for name in ('rollout_000', 'rollout_001', 'rollout_002'):
        shutil.copytree(task / name, episodes / name)
    without_topics(task / 'rollout_003', episodes / 'rollout_003', '/camera/depth/image_raw')
    assert _run(tmp_path / 'out', demo_npz, episodes, '--no-plots', '--set', 'point_dims=auto', '--top-k', 3) == 0
    err = capsys.readouterr().err
    assert 'the episodes were scored in different units, 3 in 3-D (metres) and 1 in 2-D (pixels)' in err, err
    summary = _read(tmp_path / 'out' / 'summary.csv')
    assert [(r['dims'], r['rank']) for r in summary] == [('3', '1'), ('3', '2'), ('3', '3'), ('2', '1')]
    assert summary[-1]['episode'] == 'rollout_003'
    top = (tmp_path / 'out' / 'top_k.txt').read_text().split()
    assert top == [r['path'] for r in summary[:3]]  # the 3-D ones only


def _md5s(out: Path) -> dict:
    import hashlib

    return {n: hashlib.md5((out / n).read_bytes()).hexdigest() for n in ('rewards.csv', 'summary.csv', 'top_k.txt',
                                                                       'errors.json')}


def test_resume_keeps_what_is_done_and_scores_what_changed(tmp_path, demo_npz, capsys):
    task = BAGS / TASKS[0]
    episodes = tmp_path / 'episodes'
    for name in ('rollout_000', 'rollout_001'):
        shutil.copytree(task / name, episodes / name)
    out = tmp_path / 'out'
    args = [demo_npz, episodes, '--set', 'point_dims=auto', '--top-k', 1]
    assert _run(out, *args) == 0
    first = _md5s(out)
    assert sorted(p.name for p in (out / 'records').iterdir()) == ['rollout_000.json', 'rollout_001.json']
    capsys.readouterr()
    assert _run(out, *args, '--resume') == 0
    assert 'scored 2 episode(s) (2 kept from before)' in capsys.readouterr().out
    assert _md5s(out) == first
    truncate_bag(task / 'rollout_001', tmp_path / 'cut', 0.7)  # rollout_001's content changes: scored again
    shutil.rmtree(episodes / 'rollout_001')
    shutil.copytree(tmp_path / 'cut', episodes / 'rollout_001')
    assert _run(out, *args, '--resume') == 0
    assert '(1 kept from before)' in capsys.readouterr().out
    assert _run(out, *args, '--set', 'grid_size=20', '--resume') == 0  # another configuration: all again
    assert 'kept from before' not in capsys.readouterr().out
    assert _run(out, *args) == 0  # without --resume: everything, and it says so
    out_, err = capsys.readouterr()
    assert 'kept from before' not in out_ and '2 episode record(s) of an earlier run' in err


def _consistent(out: Path) -> None:
    """What a killed run leaves agrees with itself: the outputs there are this run's, records and reward bags whole."""
    if (out / 'summary.csv').exists():
        assert (out / 'rewards.csv').exists()  # written first
        assert {r['episode'] for r in _read(out / 'summary.csv')} == {r['episode'] for r in _read(out / 'rewards.csv')}
    for rec in (out / 'records').glob('*.json') if (out / 'records').is_dir() else ():
        assert json.loads(rec.read_text())['rewards']
    for bag in (out / 'bags').iterdir() if (out / 'bags').is_dir() else ():
        assert bag.name == '.partial' or (bag / 'metadata.yaml').is_file(), bag


@pytest.mark.slow
def test_a_killed_run_is_consistent_and_resume_finishes_it_as_if_never_killed(tmp_path, demo_npz):
    import signal
    import time

    rollouts = sorted((BAGS / TASKS[0]).glob('rollout_*'))
    env = dict(os.environ, PYTHONUNBUFFERED='1')

    # A kill where the run has long work left is timed by watching its outputs; one right before a step that takes
    # milliseconds is placed by the test itself, which runs the CLI with that step replaced by SIGKILL.
    kill_before = ('import os, signal, sys; import p2r_ros.rescore as r; '
                   'setattr(r, sys.argv.pop(1), lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)); '
                   'from p2r_ros.cli.rescore import main; sys.exit(main(sys.argv[1:]))')

    def command(out, bags, *extra, before=None):
        head = ['-c', kill_before, before] if before else ['-m', 'p2r_ros.cli.rescore']
        return [sys.executable, *head, '--demo', str(demo_npz), '--out', str(out), *map(str, bags),
                '--set', 'point_dims=auto', '--top-k', '2', '--write-bags', '--sidecar', *extra]

    def run(out, bags, *extra):
        res = subprocess.run(command(out, bags, *extra), env=env, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        return res

    run(tmp_path / 'never_killed', rollouts)
    reference = _md5s(tmp_path / 'never_killed')
    def recorded(n):  # once the killed run has cleared the earlier one's outputs (and records), n of its own
        return lambda out: not (out / 'summary.csv').exists() and len(list((out / 'records').glob('*.json'))) >= n

    points = {'the earlier outputs cleared': recorded(0), 'one episode recorded, the next being scored': recorded(1),
              'every episode recorded, before rewards.csv': 'write_rewards',
              'rewards.csv written, before summary.csv': 'write_summary'}
    for i, (point, reached) in enumerate(points.items()):
        out = tmp_path / f'killed_{i}'
        run(out, rollouts[:2])  # an earlier run's outputs, of two episodes, in the same folder
        before = reached if isinstance(reached, str) else None
        proc = subprocess.Popen(command(out, rollouts, before=before), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            while before is None and not reached(out) and proc.poll() is None:
                time.sleep(0.002)
            if before is None:
                proc.send_signal(signal.SIGKILL)
        finally:
            proc.wait(timeout=120)
        assert proc.returncode == -signal.SIGKILL, f'the run ended before the kill point ({point})'
        _consistent(out)
        if (out / 'summary.csv').exists():
            assert len(_read(out / 'summary.csv')) == len(rollouts), point  # never the earlier run's two
        run(out, rollouts, '--resume')
        assert _md5s(out) == reference, point
        _consistent(out)


def test_the_record_names_the_matcher_and_the_start_s_warnings_are_problems(tmp_path, demo_npz, capsys):
    """A rollout of another camera (corner2) without poses, the cross-view matcher's weights missing: the episode is
    scored by sift, its record says so, and the fallback's warning reaches the run's output."""
    bag = BAGS / 'corner2' / TASKS[0] / 'rollout_000'
    rc = _run(tmp_path / 'out', demo_npz, bag, '--no-plots', '--set', 'view_warp=off', '--set',
              f'descriptors_weights={tmp_path / "missing.pt"}')
    err = capsys.readouterr().err
    assert rc == 0 and 'is matched with sift, which is unreliable across views' in err, err
    rec = json.loads(next((tmp_path / 'out' / 'records').glob('*.json')).read_text())
    assert rec['matcher'] == 'sift' and any('missing.pt' in p for p in rec['problems'])
