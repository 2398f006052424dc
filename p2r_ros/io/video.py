"""Reading demo videos (mp4, avi, ...) into RGB frames, for the human-with-a-phone case."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from p2r_ros.core.types import Frame
from p2r_ros.errors import DemoError

VIDEO_SUFFIXES = ('.mp4', '.avi', '.mov', '.mkv', '.webm', '.m4v')


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def iter_video(path: str | Path, *, max_frames: int | None = None) -> Iterator[Frame]:
    """Yield RGB frames of a video file, stamped from its frame rate (30 Hz when unknown)."""
    path = Path(path)
    if not path.is_file():
        msg = f'video {path} does not exist'
        raise DemoError(msg)
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        msg = f'video {path} cannot be opened; is it a video file OpenCV can decode (mp4/avi)?'
        raise DemoError(msg)
    fps = cap.get(cv2.CAP_PROP_FPS)
    period_ns = int(1e9 / fps) if fps and fps > 0 else int(1e9 / 30)
    i = 0
    try:
        while max_frames is None or i < max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            rgb = np.ascontiguousarray(bgr[..., ::-1]) if bgr.ndim == 3 else np.repeat(bgr[..., None], 3, 2)
            yield Frame(rgb=rgb, stamp_ns=i * period_ns)
            i += 1
    finally:
        cap.release()


def read_video(path: str | Path, *, max_frames: int | None = None) -> list[Frame]:
    return list(iter_video(path, max_frames=max_frames))


def write_video(path: str | Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    """Write ``(H, W, 3) uint8`` RGB frames as an MJPG .avi or mp4v .mp4 (for tests and previews)."""
    path = Path(path)
    h, w = frames[0].shape[:2]
    fourcc = cv2.VideoWriter_fourcc(*('mp4v' if path.suffix == '.mp4' else 'MJPG'))
    out = cv2.VideoWriter(str(path), fourcc, fps, (w, h))
    for f in frames:
        out.write(np.ascontiguousarray(f[..., ::-1]))
    out.release()
    return path
