"""How many threads OpenCV uses in p2r processes.

The per-frame calls of an episode (Lucas-Kanade on tens of points, colour conversion and patch
sampling of small windows) lose more to OpenCV handing work to its thread pool than they gain from
it (docs/performance.md). SIFT's detection at an episode start gains from threads, and so does
tracking a demo's whole 1024-point grid. So the node, ``p2r-rescore`` (in each process that scores)
and the benchmarks call :func:`single_threaded` once, the SIFT matcher raises the count for its
detection with :func:`at_least`, and ``p2r-demo prepare`` keeps OpenCV's default.

Changing the count costs little on an idle machine and up to half a millisecond on a busy one, so it
is done once per process and once per episode start, never per frame.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import cv2

#: OpenCV's own thread count in this process before p2r changed it (the number of CPUs by default).
DEFAULT_THREADS = max(1, cv2.getNumThreads())


def single_threaded() -> None:
    """Run OpenCV single-threaded in this process (idempotent and cheap when already so)."""
    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)


@contextlib.contextmanager
def at_least(n: int = DEFAULT_THREADS) -> Iterator[None]:
    """OpenCV calls inside use at least ``n`` threads; the previous count is restored after."""
    before = cv2.getNumThreads()
    if before >= n:
        yield
        return
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)
