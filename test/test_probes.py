"""The probes of issue 22: each bad input gets its answer, and nothing already done is lost."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import BAGS, TASKS

from p2r_ros.cli.rescore import main as rescore_main


def _rescore(out: Path, demo: Path, *args: object) -> int:
    return rescore_main(['--demo', str(demo), '--out', str(out), *map(str, args)])


def _rows(path: Path) -> list[dict]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_r1_lucas_kanade_tracks_more_points_than_one_remap_call_takes():
    from p2r_ros.config import scorer_config
    from p2r_ros.core.track import make_tracker, track_sequence
    from p2r_ros.core.types import Frame

    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (128, 128, 3)).astype(np.uint8)
    frames = [Frame(rgb=img, stamp_ns=0), Frame(rgb=np.roll(img, 1, axis=1), stamp_ns=1)]
    pts = rng.uniform(5, 120, (5000, 2)).astype(np.float32)  # SHRT_MAX / 9 px patches = 3640 per call
    tracks, visible = track_sequence(make_tracker(scorer_config(tracker='lk')), frames, pts)
    assert tracks.shape == (2, 5000, 2) and visible[1].mean() > 0.9


def test_r2_an_episode_whose_reward_bag_cannot_be_written_is_kept_with_the_reason(tmp_path, demo_npz, capsys):
    bag = BAGS / TASKS[0] / 'rollout_000'
    loose = tmp_path / 'loose'
    loose.mkdir()
    shutil.copy(next(bag.glob('*.mcap')), loose / 'take.mcap')  # a bare .mcap: no metadata.yaml to copy
    rc = _rescore(tmp_path / 'out', demo_npz, loose / 'take.mcap', bag, '--write-bags', '--no-plots')
    err = capsys.readouterr().err
    summary = _rows(tmp_path / 'out' / 'summary.csv')
    assert sorted(r['episode'] for r in summary) == ['rollout_000', 'take.mcap']  # nothing scored is dropped
    assert (tmp_path / 'out' / 'bags' / 'rollout_000' / 'metadata.yaml').is_file()
    if not (tmp_path / 'out' / 'bags' / 'take.mcap').exists():
        assert 'scored, but no reward bag was written' in err
    assert rc == 0


def test_r3_an_out_that_cannot_be_written_is_one_line_and_exit_2_before_any_work(tmp_path, demo_npz, capsys):
    afile = tmp_path / 'afile'
    afile.write_text('x')
    assert _rescore(afile, demo_npz, BAGS / TASKS[0] / 'rollout_000') == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'is a file, not a folder' in err[0]
    ro = tmp_path / 'ro'
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root writes anywhere: a read-only bind is what a user would meet
            pytest.skip('running as root: a mode-500 folder is writable')
        assert _rescore(ro / 'out', demo_npz, BAGS / TASKS[0] / 'rollout_000') == 2
        assert 'cannot write into --out' in capsys.readouterr().err
    finally:
        ro.chmod(0o700)


def test_r3_a_full_or_read_only_disk_is_refused_before_any_work(tmp_path, monkeypatch):
    from p2r_ros.errors import OutputError
    from p2r_ros.rescore import check_out_dir

    def refuse(self, data):  # as on a read-only file system
        raise OSError(30, 'Read-only file system')

    monkeypatch.setattr(Path, 'write_bytes', refuse)
    with pytest.raises(OutputError, match='Read-only file system'):
        check_out_dir(tmp_path / 'out')


def test_r5_a_second_run_into_one_out_leaves_only_its_own_outputs(tmp_path, demo_npz):
    out = tmp_path / 'out'
    bags = sorted((BAGS / TASKS[0]).glob('rollout_*'))
    assert _rescore(out, demo_npz, *bags, '--write-bags') == 0
    assert len(list((out / 'bags').iterdir())) == len(bags)
    assert _rescore(out, demo_npz, bags[0], '--write-bags') == 0
    assert sorted(p.name for p in (out / 'bags').iterdir()) == [bags[0].name]
    assert sorted(p.stem for p in (out / 'plots').glob('*.png')) == sorted([bags[0].name, 'rewards'])
    assert [r['episode'] for r in _rows(out / 'summary.csv')] == [bags[0].name]


def test_r4_a_full_disk_while_writing_is_one_line_and_resume_finishes(tmp_path, demo_npz, monkeypatch, capsys):
    import p2r_ros.rescore as rescore

    out = tmp_path / 'out'
    bags = sorted((BAGS / TASKS[0]).glob('rollout_*'))[:2]
    real = rescore.write_rewards

    def full(*a, **kw):
        raise OSError(28, 'No space left on device')

    monkeypatch.setattr(rescore, 'write_rewards', full)
    assert _rescore(out, demo_npz, *bags, '--no-plots') == 2
    err = capsys.readouterr().err
    assert 'No space left on device' in err and '--resume' in err and 'Traceback' not in err
    assert len(list((out / 'records').glob('*.json'))) == len(bags)  # what was scored is recorded
    monkeypatch.setattr(rescore, 'write_rewards', real)
    assert _rescore(out, demo_npz, *bags, '--no-plots', '--resume') == 0
    assert 'kept from before' in capsys.readouterr().out
    assert len(_rows(out / 'summary.csv')) == len(bags)


def test_r7_a_weights_file_that_is_missing_is_refused_at_the_set():
    from p2r_ros.live import LivePipeline

    class Sink:
        def reward(self, scored): ...
        def episode_return(self, value): ...
        def log(self, level, text): ...

    p = LivePipeline({}, sink=Sink(), threaded=False)
    try:
        why = p.check({'descriptors_weights': '/nonexistent/weights.pt'})
        assert 'descriptors_weights' in why and 'is not a file' in why
        assert 'ptrack_weights' in p.check({'ptrack_weights': '/nonexistent/ptrack.pt'})
        assert p.check({'descriptors_weights': ''}) == ''
    finally:
        p.close()


@pytest.mark.parametrize('args, rc', [(['--help'], 0), (['--bogus'], 2)])
def test_r10_reward_node_help_and_unknown_arguments_exit_before_ros(args, rc):
    env = {**os.environ, 'ROS_DOMAIN_ID': '0'}  # it must not matter: nothing starts
    proc = subprocess.run([sys.executable, '-m', 'p2r_ros.node', *args], capture_output=True, text=True, timeout=60,
                          env=env)
    assert proc.returncode == rc, proc.stderr
    out = proc.stdout + proc.stderr
    assert 'usage: reward_node' in out
    if rc == 0:
        assert '--ros-args' in out
    else:
        assert 'unrecognized arguments: --bogus' in out


def test_r16_ros2_run_finds_the_package_after_the_pip_set_up():
    """What `ros2 run p2r_ros reward_node` resolves: the package's prefix through AMENT_PREFIX_PATH (scripts/ros_env.sh
    puts the venv there), and an executable in its lib/p2r_ros/ (scripts/setup.sh writes them)."""
    from ament_index_python.packages import get_package_prefix

    prefix = Path(get_package_prefix('p2r_ros'))
    exe = prefix / 'lib' / 'p2r_ros' / 'reward_node'
    assert exe.is_file() and os.access(exe, os.X_OK)
    proc = subprocess.run([str(exe), '--help'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and 'usage: reward_node' in proc.stdout


def test_r14_the_documented_venv_start_line_listens_where_the_bundled_bags_publish():
    text = (Path(__file__).resolve().parents[1] / 'msg_docs' / 'README.md').read_text()
    block = text[text.index('# pip venv'):text.index('```', text.index('# pip venv'))]
    for remap in ('color/image_raw:=/camera/color/image_raw', 'depth/image_raw:=/camera/depth/image_raw',
                  'color/camera_info:=/camera/color/camera_info'):
        assert remap in block, block


@pytest.mark.slow
def test_r13_the_figures_the_docs_show_are_a_run_s(tmp_path):
    """msg_docs' session (the node on bags/drawer-open-v3/rollout_000 against demo_00 with config/p2r_reward.yaml)
    shows a start answer, a first reward and a return: they are what the rescorer gives for the same frames
    (the same rewards as live, by construction; test_node_e2e checks live against offline)."""
    import re

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / 'out'
    task = BAGS / 'drawer-open-v3'
    assert rescore_main(['--demo', str(task / 'demo_00'), '--out', str(out), str(task / 'rollout_000'),
                         '--config', str(root / 'config' / 'p2r_reward.yaml'), '--no-plots']) == 0
    rewards = [float(r['reward']) for r in _rows(out / 'rewards.csv')]
    summary = _rows(out / 'summary.csv')[0]
    import json as _json

    record = _json.loads(next((out / 'records').glob('*.json')).read_text())
    for doc in ('msg_docs/README.md', 'msg_docs/services.md'):
        text = (root / doc).read_text()
        for ret, frames in re.findall(r'episode return (-?\d+\.\d+) over (\d+) frames', text):
            assert float(ret) == pytest.approx(float(summary['return']), abs=5e-7), doc
            assert int(frames) == len(rewards), doc
        for kept, total in re.findall(r'(\d+)/(\d+) points matched', text):
            assert int(total) == record['points'], (doc, record['points'])
    text = (root / 'msg_docs' / 'README.md').read_text()
    shown = [float(x) for x in re.findall(r'^data: (-?\d+\.\d+)', text, re.M)]
    assert shown[0] == pytest.approx(rewards[0], abs=1e-5)  # the first reward (a Float32)
    assert shown[-1] == pytest.approx(float(summary['return']), abs=1e-5)  # the latched return
