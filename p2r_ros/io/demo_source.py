"""Loading a demo from any source: a prepared ``.npz``, a rosbag2 bag, or a video file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from p2r_ros.core.demo import load_demo_npz, prepare_demo
from p2r_ros.core.types import DemoTracks, Frame
from p2r_ros.errors import BagError, DemoError
from p2r_ros.io.sync import DEFAULT_TOLERANCE_S
from p2r_ros.io.bag import BagFrameReader, CameraTopics, is_bag, source_hash
from p2r_ros.io.video import is_video, iter_video, read_video

_NOT_A_DEMO = 'pass a prepared .npz, a rosbag2 bag directory or a video file'


def check_demo_source(path: str | Path, topics: CameraTopics = CameraTopics()) -> None:
    """Raise :class:`DemoError` when ``path`` cannot be a demo; quick (nothing is prepared).

    A ``.npz`` is loaded (so its arrays are checked); a bag is opened and must hold the colour topic; a
    video must give a first frame. What preparing a bag or a video finds later is reported then.
    """
    p = Path(path)
    if p.suffix == '.npz':
        load_demo_npz(p)
        return
    if not p.exists():
        msg = f'demo {p} does not exist; {_NOT_A_DEMO}'
        raise DemoError(msg)
    if is_bag(p):
        try:
            with BagFrameReader(p, topics) as reader:
                names = reader.topic_names
        except BagError as err:
            msg = f'demo bag unusable: {err}'
            raise DemoError(msg) from err
        if topics.color not in names:
            msg = (f'demo bag {p} has no topic {topics.color} (it has {", ".join(names) or "none"}); set '
                   'demo_color_topic')
            raise DemoError(msg)
    elif is_video(p):
        if next(iter_video(p, max_frames=1), None) is None:
            msg = f'video {p} has no frames'
            raise DemoError(msg)
    else:
        msg = f'demo {p} is neither a .npz, a rosbag2 bag (directory with metadata.yaml, or .mcap) nor a video'
        raise DemoError(msg)


def read_demo_frames(path: str | Path, topics: CameraTopics = CameraTopics(), *,
                     tolerance_s: float = DEFAULT_TOLERANCE_S, undistort: bool = True) -> tuple[list[Frame], list[str]]:
    """Frames of a demo bag (rectified where its camera_info has distortion and ``undistort``) or video, and the
    problems met reading them."""
    p = Path(path)
    if not p.exists():
        msg = f'demo {p} does not exist; {_NOT_A_DEMO}'
        raise DemoError(msg)
    if is_bag(p):
        try:
            with BagFrameReader(p, topics, tolerance_s=tolerance_s, undistort=undistort) as reader:
                frames = list(reader.frames())
                return frames, reader.problems
        except BagError as err:
            msg = f'demo bag unusable: {err}'
            raise DemoError(msg) from err
    if is_video(p):
        return read_video(p), []
    msg = f'demo {p} is neither a .npz, a rosbag2 bag (directory with metadata.yaml, or .mcap) nor a video'
    raise DemoError(msg)


def load_demo(path: str | Path, config: Any, topics: CameraTopics = CameraTopics(), *,
              tolerance_s: float = DEFAULT_TOLERANCE_S) -> DemoTracks:
    """A prepared demo from ``path``: read a ``.npz`` as is; prepare a bag or a video now."""
    p = Path(path)
    if p.suffix == '.npz':
        return load_demo_npz(p)
    frames, problems = read_demo_frames(p, topics, tolerance_s=tolerance_s, undistort=config.undistort)
    source = {'path': str(p.resolve()), 'sha256': source_hash(p), 'problems': problems,
              'kind': 'bag' if is_bag(p) else 'video'}
    return prepare_demo(frames, config, source=source)
