"""The package as ROS users get it: colcon build of the ament_python package, and its console scripts."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXES = ('reward_node', 'p2r-demo', 'p2r-rescore', 'p2r-play', 'p2r-sim', 'p2r-bench', 'p2r-train')


def test_package_xml_is_format_3_and_lists_dependencies():
    root = ElementTree.parse(ROOT / 'package.xml').getroot()
    assert root.get('format') == '3' and root.findtext('name') == 'p2r_ros'
    deps = {e.text for e in root.iter('exec_depend')}
    assert {'rclpy', 'std_msgs', 'sensor_msgs', 'std_srvs', 'diagnostic_msgs', 'python3-numpy',
            'python3-opencv', 'python3-yaml'} <= deps
    assert root.find('export/build_type').text == 'ament_python'
    assert (ROOT / 'resource' / 'p2r_ros').is_file()


def test_package_xml_lists_every_ros_package_and_pip_module_the_code_imports():
    import re

    root = ElementTree.parse(ROOT / 'package.xml').getroot()
    deps = {e.text for e in root.iter('exec_depend')}
    imported = set()
    for path in (ROOT / 'p2r_ros').rglob('*.py'):
        imported |= set(re.findall(r'^\s*(?:from|import) (rclpy|rcl_interfaces|[a-z]+_(?:msgs|srvs)|mcap|rosbags)\b',
                                   path.read_text(), re.M))
    keys = {'mcap': 'python3-mcap-pip', 'rosbags': 'python3-rosbags-pip'}
    assert {'rclpy', 'rcl_interfaces', 'mcap'} <= imported
    assert {keys.get(m, m) for m in imported} <= deps


@pytest.mark.slow
def test_colcon_build_installs_scripts_marker_and_config(tmp_path):
    colcon = shutil.which('colcon') or str(Path(sys.executable).with_name('colcon'))
    if not Path(colcon).exists():
        pytest.skip('colcon is not installed (pip install colcon-common-extensions)')
    src = tmp_path / 'ws' / 'src' / 'p2r_ros'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns('.venv', '.git', '.cache', 'bags', '*.egg-info',
                                                             'build', 'install', 'log', '__pycache__'))
    res = subprocess.run([colcon, 'build', '--packages-select', 'p2r_ros'], cwd=tmp_path / 'ws',
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    prefix = tmp_path / 'ws' / 'install' / 'p2r_ros'
    for exe in EXES:  # where `ros2 run p2r_ros <exe>` looks
        assert (prefix / 'lib' / 'p2r_ros' / exe).is_file(), exe
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'p2r_ros').is_file()
    assert (prefix / 'share' / 'p2r_ros' / 'config' / 'p2r_reward.yaml').is_file()
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    code = 'from ament_index_python.packages import get_package_share_directory as g; print(g("p2r_ros"))'
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == str(prefix / 'share' / 'p2r_ros'), out.stderr
    help_ = subprocess.run([str(prefix / 'lib' / 'p2r_ros' / 'p2r-rescore'), '--help'], env=env,
                           capture_output=True, text=True, timeout=60)
    assert help_.returncode == 0 and '--top-k' in help_.stdout


def test_venv_console_scripts_exist():
    bindir = Path(sys.executable).parent
    for exe in EXES:
        assert (bindir / exe).is_file(), f'{exe} is not installed; run pip install -e .'
