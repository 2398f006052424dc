"""Domain errors of p2r_ros.

Every error a user can cause is a :class:`P2RError` subclass whose message says what was
wrong and what to do about it. Adapters (the node, the CLIs) catch ``P2RError`` and turn it
into a service answer or one line on stderr; anything else is a bug.
"""

from __future__ import annotations


class P2RError(Exception):
    """Base class of every error p2r_ros raises on purpose."""


class ConfigError(P2RError):
    """A configuration value is missing, of the wrong type or out of range."""


class InputError(P2RError):
    """A frame, image or array handed to the core is unusable (shape, encoding, NaN, size change)."""


class DemoError(P2RError):
    """The demo could not be read, prepared or loaded, or nothing task-relevant is left in it."""


class EpisodeStateError(P2RError):
    """An episode call came out of order (step before start, start twice, end without start)."""


class BagError(P2RError):
    """A rosbag2 bag is missing, truncated, corrupt, or lacks a topic that is needed."""


class BackendError(P2RError):
    """A tracker or matcher backend is unknown, or its model, weights or repository are missing."""


class OutputError(P2RError):
    """An output folder or file cannot be written (a file in the way, a read-only or full disk)."""
