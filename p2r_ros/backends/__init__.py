"""Backends outside the core, registered by name (:mod:`p2r_ros.core.registry`).

Importing this package is cheap: each factory imports its module (and torch) when the backend is first
built. Trackers: ``cotracker`` (a local CoTracker3 checkpoint), ``ptrack`` (the tracker trained here).
Matchers: ``dinov2`` (local weights), ``descriptors`` (trained here), ``aliked`` and ``disk`` (LightGlue).
"""

from __future__ import annotations

from typing import Any

from p2r_ros.core.registry import register


def _cotracker(config: Any) -> Any:
    from p2r_ros.backends.cotracker import CoTrackerOnline

    return CoTrackerOnline.from_config(config)


def _ptrack(config: Any) -> Any:
    from p2r_ros.backends.ptrack import PtrackTracker

    return PtrackTracker.from_config(config)


def _dinov2(config: Any) -> Any:
    from p2r_ros.backends.dinov2 import DinoV2Matcher

    return DinoV2Matcher.from_config(config)


def _descriptors(config: Any) -> Any:
    from p2r_ros.backends.descriptors import DescriptorMatcher

    return DescriptorMatcher.from_config(config)


def _lightglue(kind: str) -> Any:
    def factory(config: Any) -> Any:
        from p2r_ros.backends.lightglue import LightGlueMatcher

        return LightGlueMatcher(kind, device=config.device)

    return factory


register('tracker', 'cotracker', _cotracker)
register('tracker', 'ptrack', _ptrack)
register('matcher', 'dinov2', _dinov2)
register('matcher', 'descriptors', _descriptors)
register('matcher', 'aliked', _lightglue('aliked'))
register('matcher', 'disk', _lightglue('disk'))
