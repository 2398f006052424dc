"""Building rclpy sensor_msgs from numpy frames (test helper)."""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import CameraInfo, Image

from p2r_ros.io.images import image_fields


def image(arr: np.ndarray, encoding: str, stamp_ns: int, frame_id: str = 'camera') -> Image:
    f = image_fields(arr, encoding)
    msg = Image(height=f['height'], width=f['width'], encoding=f['encoding'], is_bigendian=f['is_bigendian'],
                step=f['step'], data=f['data'])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.header.frame_id = frame_id
    return msg


def camera_info(K: np.ndarray, h: int, w: int, stamp_ns: int) -> CameraInfo:
    msg = CameraInfo(height=h, width=w, k=[float(x) for x in K.ravel()])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return msg


def compressed(fmt: str, data: bytes, stamp_ns: int, frame_id: str = 'camera'):
    """A sensor_msgs/CompressedImage (format and bytes from p2r_ros.io.transcode / images)."""
    from sensor_msgs.msg import CompressedImage

    msg = CompressedImage(format=fmt, data=bytes(data))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.header.frame_id = frame_id
    return msg
