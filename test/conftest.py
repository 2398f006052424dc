"""Shared test set-up: loopback-only DDS on a private domain, and paths to the bundled bags."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# DDS must never leave the machine, and parallel runs must not see each other's nodes.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(10 + os.getpid() % 90))
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'
TASKS = ('drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3')
sys.path.insert(0, str(Path(__file__).parent))


def bag_summary(path: Path) -> dict:
    from p2r_ros.sim.dataset import read_summary

    return read_summary(path)


@pytest.fixture(scope='session', autouse=True)
def compiled_kernels() -> None:
    """Compile the numba kernels once, before any test, as offline scoring uses them: on a fresh clone the first
    compile takes seconds, and the CLIs that tests start in other processes then load them from the on-disk
    cache. (In-process tests of the live pipeline then run the compiled kernels too; the node's own processes
    run the numpy ones, and the tests that compare live with offline rewards compare the two.)"""
    from p2r_ros.core import kernels

    kernels.use_compiled()


@pytest.fixture(scope='session')
def demo_npz(tmp_path_factory):
    """``bags/drawer-open-v3/demo_00`` prepared once for the session (3-D tracks too: ``point_dims`` auto)."""
    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.demo_source import load_demo

    path = tmp_path_factory.mktemp('demo') / 'demo.npz'
    return save_demo(load_demo(BAGS / 'drawer-open-v3' / 'demo_00', scorer_config(point_dims='auto')), path)
