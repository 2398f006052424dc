"""Camera layouts: the topic names and transports that common ROS 2 camera drivers publish.

``camera: realsense`` on the node (or ``--camera realsense`` on the CLIs) reads these topics instead of the
defaults (``color/image_raw`` remapped by hand). msg_docs/topics.md has the same table, for ``-r`` remapping.
"""

from __future__ import annotations

from dataclasses import dataclass

from p2r_ros.errors import ConfigError
from p2r_ros.io.bag import CameraTopics


@dataclass(frozen=True)
class CameraPreset:
    """A driver's layout: its topics (depth registered to colour), the depth it publishes, and what to launch it with."""

    topics: CameraTopics
    depth: str
    launch: str


CAMERA_PRESETS: dict[str, CameraPreset] = {
    'realsense': CameraPreset(
        CameraTopics('/camera/camera/color/image_raw', '/camera/camera/aligned_depth_to_color/image_raw',
                     '/camera/camera/color/camera_info', ''),
        '16UC1 mm', 'realsense2_camera 4.x: ros2 launch realsense2_camera rs_launch.py align_depth.enable:=true'),
    'orbbec': CameraPreset(
        CameraTopics('/camera/color/image_raw', '/camera/depth/image_raw', '/camera/color/camera_info', ''),
        '16UC1 mm', 'OrbbecSDK_ROS2: depth_registration:=true (depth aligned to colour on the depth topic)'),
    'zed': CameraPreset(
        CameraTopics('/zed/zed_node/rgb/image_rect_color', '/zed/zed_node/depth/depth_registered',
                     '/zed/zed_node/rgb/camera_info', ''),
        '32FC1 m', 'zed-ros2-wrapper 4.x: ros2 launch zed_wrapper zed_camera.launch.py camera_model:=<model> '
                   '(colour bgra8, rectified)'),
    'sim': CameraPreset(CameraTopics(), '16UC1 mm', 'p2r-sim recordings and p2r-play (with /camera/agent_mask)'),
}
#: The ``camera`` parameter's choices: '' keeps the topics as remapped.
CAMERA_CHOICES = ('', *CAMERA_PRESETS)


def preset_topics(name: str, fallback: CameraTopics) -> CameraTopics:
    """The topics of preset ``name``, or ``fallback`` for ''."""
    if not name:
        return fallback
    if name not in CAMERA_PRESETS:
        raise ConfigError(f'unknown camera {name!r}; choose one of {", ".join(CAMERA_PRESETS)} (or "" for the '
                          'topics as remapped)')
    return CAMERA_PRESETS[name].topics


def aligned_depth_hint(color_topic: str) -> str:
    """Where the depth registered to a colour topic is, for a driver whose colour topic this is ('' if unknown)."""
    for name, p in CAMERA_PRESETS.items():
        if p.topics.color == color_topic and name != 'sim':
            return f'{p.topics.depth} ({name}; {p.launch})'
    return ''
