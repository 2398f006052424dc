"""The ROS-free core of Points2Reward: numpy in, numpy and floats out. Never imports rclpy.

The names below are loaded on first use, so that importing one submodule (as :mod:`p2r_ros.config`
does for the backend registries) does not import the others.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    'DemoTracks': 'types', 'EpisodeRecord': 'types', 'Frame': 'types',
    'EpisodeScorer': 'episode', 'StartResult': 'episode',
    'load_demo_npz': 'demo', 'prepare_demo': 'demo', 'save_demo': 'demo',
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        msg = f'module {__name__!r} has no attribute {name!r}'
        raise AttributeError(msg)
    return getattr(importlib.import_module(f'{__name__}.{_EXPORTS[name]}'), name)
