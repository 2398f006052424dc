"""Start-up errors: the node and every CLI print one line and exit 2 for a bad parameter or argument."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import BAGS

from p2r_ros.bench.cli import main as bench_main
from p2r_ros.cli.demo import main as demo_main
from p2r_ros.cli.play import main as play_main
from p2r_ros.cli.rescore import main as rescore_main
from p2r_ros.cli.sim import main as sim_main


@pytest.mark.slow
@pytest.mark.parametrize('param,says', [
    ('tracker:=bogus', "parameter 'tracker' must be one of lk, cotracker, ptrack; got 'bogus'"),
    ('grid_size:=1000', 'Parameter grid_size out of range. Min: 2, Max: 100, value: 1000'),
    ('grid_size:=abc', "Trying to set parameter 'grid_size' to 'abc' of type 'STRING', expecting type 'INTEGER'"),
    ('sync_timeout_s:=-1.0', 'Parameter sync_timeout_s out of range'),
    ('demo_path:=/nonexistent.npz', 'prepared demo /nonexistent.npz does not exist'),
    ('min_depth_m:=20.0', "parameter 'min_depth_m' (20) must be below 'max_depth_m' (10)"),
    ('max_image_pixels:=10', 'Parameter max_image_pixels out of range'),
])
def test_node_refuses_a_bad_parameter_in_one_line(param, says):
    res = subprocess.run([sys.executable, '-m', 'p2r_ros.node', '--ros-args', '-p', param], capture_output=True,
                         text=True, timeout=120, env=dict(os.environ))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith('reward_node: error: ') and says in lines[0], lines[0]


@pytest.mark.parametrize('main,argv', [
    (demo_main, ['prepare', 'x', '--bogus']),
    (demo_main, ['prepare']),
    (rescore_main, ['--demo', 'd.npz', '--out', 'o', 'ep', '--workers', 'two']),
    (play_main, ['bag', '--rate', 'fast']),
    (play_main, ['bag', '--bogus']),
    (sim_main, ['record', '--task', 'drawer-open-v3', '--mode', 'bogus', '--out', 'x']),
    (bench_main, ['quality', '--tiers', 'Z']),
    (bench_main, []),
])
def test_cli_refuses_a_bad_argument_in_one_line(main, argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ': error: ' in err[0] and err[0].endswith('--help)'), err


def test_cli_refuses_bad_input_in_one_line(tmp_path, capsys):
    for main, argv, says in (
            (sim_main, ['record', '--task', 'bogus-v3', '--out', str(tmp_path / 'x')], 'unknown Meta-World task(s) bogus-v3'),
            (sim_main, ['record', '--task', 'drawer-open-v3', '--params', '{', '--out', str(tmp_path / 'y')],
             '--params is not valid JSON'),
            (play_main, [str(tmp_path / 'missing')], 'does not exist'),
            (bench_main, ['throughput', '--data', str(tmp_path), '--set', 'grid_size=1000'], 'must be <= 100'),
            (bench_main, ['throughput', '--data', str(tmp_path), '--task', 'drawer-open-v3'],
             'no task folder drawer-open-v3 under')):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err


@pytest.mark.slow
def test_play_gives_rclpy_only_the_ros_arguments():
    """``--map FROM:=TO`` is p2r-play's own flag: rcl must not read it as a (deprecated) remap rule."""
    res = subprocess.run([sys.executable, '-m', 'p2r_ros.cli.play', str(BAGS / 'drawer-open-v3' / 'rollout_000'),
                          '--rate', '50', '--wait-subscribers', '0', '--map', '/camera/color/image_raw:=/elsewhere',
                          '--ros-args', '-r', '__node:=player'], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    # Every message but the one on /tf_static, whose type (tf2_msgs) has no wheel: left out, with a word.
    assert 'published 657 messages' in res.stdout
    assert 'skipping /tf_static: message type tf2_msgs/msg/TFMessage is not installed' in res.stderr
    assert 'deprecated' not in res.stderr, res.stderr
