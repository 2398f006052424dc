"""Rewrite a bag's raw camera streams as a real robot's driver records them: image_transport's compressed topics.

Colour becomes ``sensor_msgs/CompressedImage`` jpeg on ``<colour topic>/compressed``; depth becomes
compressed_depth_image_transport's ``16UC1; compressedDepth png`` (or ``32FC1``) on ``<depth topic>/compressedDepth``.
Every other topic is copied as it is, so the new bag is the raw one's twin (the tests and ``p2r-bench`` score both).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from p2r_ros.errors import BagError, InputError
from p2r_ros.io import images
from p2r_ros.io.bag import (COMPRESSED_SUBTOPIC, COMPRESSED_TYPE, IMAGE_TYPE, CameraTopics, open_writer, typestore)


def jpeg_message(rgb: np.ndarray, quality: int = 90) -> tuple[str, bytes]:
    """``(format, data)`` of a jpeg CompressedImage of ``(H, W, 3) uint8`` RGB, as image_transport's compressed
    publisher writes it (format ``rgb8; jpeg compressed bgr8``)."""
    good, buf = cv2.imencode('.jpg', np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not good:
        raise InputError('the colour image could not be encoded as jpeg')
    return 'rgb8; jpeg compressed bgr8', buf.tobytes()


def compress_bag(src: str | Path, dst: str | Path, *, topics: CameraTopics = CameraTopics(), jpeg_quality: int = 90,
                 depth_encoding: str = '16UC1', keep_raw: bool = False) -> Path:
    """Write ``dst``: ``src`` with its colour and depth topics compressed as image_transport names them.

    Args:
        topics: the raw colour and depth topics of ``src``.
        depth_encoding: ``16UC1`` (millimetres) or ``32FC1`` (quantized inverse depth).
        keep_raw: also keep the raw topics (a bag that holds both, as a recorder of every topic makes).
    """
    from rosbags.highlevel import AnyReader

    ts = typestore()
    Compressed = ts.types[COMPRESSED_TYPE]
    roles = {topics.color: 'color', topics.depth: 'depth'}
    writer = open_writer(dst)
    with writer:
        try:
            with AnyReader([Path(src)], default_typestore=ts) as reader:
                conn_map: dict[int, Any] = {}
                packed: dict[int, Any] = {}
                for c in reader.connections:
                    role = roles.get(c.topic) if c.msgtype == IMAGE_TYPE else None
                    if role is None or keep_raw:
                        conn_map[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data,
                                                               rihs01=c.digest, typestore=ts)
                    if role is not None:
                        sub = f'{c.topic.rstrip("/")}/{COMPRESSED_SUBTOPIC[role]}'
                        packed[c.id] = (role, writer.add_connection(sub, COMPRESSED_TYPE, typestore=ts))
                for c, log_ns, raw in reader.messages():
                    if c.id in conn_map:
                        writer.write(conn_map[c.id], log_ns, raw)
                    if c.id not in packed:
                        continue
                    role, out = packed[c.id]
                    msg = reader.deserialize(raw, c.msgtype)
                    if role == 'color':
                        fmt, data = jpeg_message(images.color_to_rgb(msg, c.topic), jpeg_quality)
                    else:
                        fmt, data = images.compressed_depth_message(images.depth_to_metres(msg, c.topic), depth_encoding)
                    m = Compressed(header=msg.header, format=fmt, data=np.frombuffer(data, np.uint8))
                    writer.write(out, log_ns, ts.serialize_cdr(m, COMPRESSED_TYPE))
        except (BagError, InputError):
            raise
        except Exception as err:
            raise BagError(f'bag {src} could not be transcoded ({type(err).__name__}: {err})') from err
    return Path(dst)
