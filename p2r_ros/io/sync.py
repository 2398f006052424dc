"""Pairing a colour stream with optional depth and mask streams by stamp, with bounded memory.

ROS-free (message_filters is not available as a wheel): the node feeds it messages with their
stamps and gets ``(stamp, colour, depth, mask)`` groups back. A colour image waits at most
``timeout_ns`` (in receipt time) for its companions; then it is dropped and counted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any


@dataclass
class SyncedGroup:
    stamp_ns: int
    color: Any
    depth: Any = None
    mask: Any = None
    received_ns: int = 0


@dataclass
class StampSynchronizer:
    """Approximate-time pairing of colour with depth and/or mask.

    Args:
        need_depth, need_mask: which companions a colour image waits for.
        tolerance_ns: largest stamp difference of a pair.
        timeout_ns: how long (receipt time) a colour image waits before it is dropped.
        history: how many companion messages are remembered.
    """

    need_depth: bool
    need_mask: bool
    tolerance_ns: int
    timeout_ns: int
    history: int = 16
    dropped_unpaired: int = 0
    _pending: deque = field(default_factory=deque)
    _depth: deque = field(default_factory=deque)
    _mask: deque = field(default_factory=deque)

    def __post_init__(self) -> None:
        self._depth = deque(maxlen=self.history)
        self._mask = deque(maxlen=self.history)
        self._pending = deque(maxlen=self.history)

    def _closest(self, buf: deque, stamp: int) -> Any:
        best, best_dt = None, None
        for s, msg in buf:
            dt = abs(s - stamp)
            if dt <= self.tolerance_ns and (best_dt is None or dt < best_dt):
                best, best_dt = msg, dt
        return best

    def _try(self, group: SyncedGroup) -> bool:
        if self.need_depth and group.depth is None:
            group.depth = self._closest(self._depth, group.stamp_ns)
        if self.need_mask and group.mask is None:
            group.mask = self._closest(self._mask, group.stamp_ns)
        return (not self.need_depth or group.depth is not None) and (not self.need_mask or group.mask is not None)

    def _drain(self, now_ns: int) -> list[SyncedGroup]:
        out = []
        keep: deque = deque(maxlen=self.history)
        for g in self._pending:
            if self._try(g):
                out.append(g)
            elif now_ns - g.received_ns > self.timeout_ns:
                self.dropped_unpaired += 1
            else:
                keep.append(g)
        self._pending = keep
        out.sort(key=lambda g: g.stamp_ns)
        return out

    def add_color(self, stamp_ns: int, msg: Any, now_ns: int) -> list[SyncedGroup]:
        if len(self._pending) == self._pending.maxlen:
            self.dropped_unpaired += 1
        self._pending.append(SyncedGroup(stamp_ns, msg, received_ns=now_ns))
        return self._drain(now_ns)

    def add_depth(self, stamp_ns: int, msg: Any, now_ns: int) -> list[SyncedGroup]:
        self._depth.append((stamp_ns, msg))
        return self._drain(now_ns)

    def add_mask(self, stamp_ns: int, msg: Any, now_ns: int) -> list[SyncedGroup]:
        self._mask.append((stamp_ns, msg))
        return self._drain(now_ns)

    def poll(self, now_ns: int) -> list[SyncedGroup]:
        """Expire colour images that waited too long (call periodically)."""
        return self._drain(now_ns)

    @property
    def pending(self) -> int:
        return len(self._pending)
