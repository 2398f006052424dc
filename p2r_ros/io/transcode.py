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
from p2r_ros.io.bag import (COMPRESSED_TYPE, IMAGE_TYPE, CameraTopics, compressed_topic, make_image_msg, open_writer,
                            typestore)


def jpeg_message(rgb: np.ndarray, quality: int = 90) -> tuple[str, bytes]:
    """``(format, data)`` of a jpeg CompressedImage of ``(H, W, 3) uint8`` RGB, as image_transport's compressed
    publisher writes it (format ``rgb8; jpeg compressed bgr8``)."""
    good, buf = cv2.imencode('.jpg', np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not good:
        raise InputError('the colour image could not be encoded as jpeg')
    return 'rgb8; jpeg compressed bgr8', buf.tobytes()


def distortion_maps(K: np.ndarray, model: str, D: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps that make a pinhole image of intrinsics ``K`` look as a lens of ``model`` / ``D`` sees it:
    for each pixel of the distorted image, where it lies in the pinhole one (the inverse of rectification)."""
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    if model == 'equidistant':
        und = cv2.fisheye.undistortPoints(pts, K, D[:4], P=K)
    else:
        und = cv2.undistortPoints(pts, K, D, P=K)
    und = und.reshape(h, w, 2).astype(np.float32)
    return und[..., 0], und[..., 1]


def transcode_bag(src: str | Path, dst: str | Path, *, topics: CameraTopics = CameraTopics(),
                  out_topics: CameraTopics | None = None, compress: bool = True, jpeg_quality: int = 90,
                  depth_encoding: str = '16UC1', keep_raw: bool = False,
                  distortion: tuple[str, Any] | None = None) -> Path:
    """Write ``dst``: ``src`` with its camera streams as a real camera's driver records them.

    Args:
        topics: the raw colour, depth, camera_info and mask topics of ``src``.
        out_topics: the topic names in ``dst`` (a camera's layout, e.g. RealSense's); ``topics`` where None.
        compress: colour as jpeg on ``<colour>/compressed``, depth as compressedDepth on ``<depth>/compressedDepth``
            (``depth_encoding`` ``16UC1`` millimetres, or ``32FC1`` quantized inverse depth); else raw Images.
        keep_raw: with ``compress``, also keep the raw topics (a bag that holds both).
        distortion: ``(model, coefficients)``: the images are warped as that lens would see them (colour bilinear,
            depth and mask nearest) and camera_info carries the model, as a real camera's does.
    """
    from rosbags.highlevel import AnyReader

    ts = typestore()
    Compressed = ts.types[COMPRESSED_TYPE]
    out_topics = out_topics or topics
    roles = {topics.color: 'color', topics.depth: 'depth', topics.agent_mask: 'mask', topics.camera_info: 'info'}
    rename = {getattr(topics, f): getattr(out_topics, f) for f in ('color', 'depth', 'camera_info', 'agent_mask')}
    maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    D = None if distortion is None else np.asarray(distortion[1], np.float64)

    def warp(arr: np.ndarray, nearest: bool) -> np.ndarray:
        if 'map' not in maps:
            raise BagError(f'bag {src}: an image came before any camera_info on {topics.camera_info}; the distortion '
                           'needs its K')
        return images.remap_image(arr, maps['map'], nearest=nearest)

    writer = open_writer(dst)
    with writer:
        try:
            with AnyReader([Path(src)], default_typestore=ts) as reader:
                conns = {}
                for c in reader.connections:
                    role = roles.get(c.topic)
                    image = role in ('color', 'depth') and c.msgtype == IMAGE_TYPE
                    name = rename.get(c.topic, c.topic)
                    if not (image and compress) or keep_raw:
                        conns[(c.id, 'raw')] = writer.add_connection(name, c.msgtype, msgdef=c.msgdef.data,
                                                                     rihs01=c.digest, typestore=ts)
                    if image and compress:
                        conns[(c.id, 'packed')] = writer.add_connection(compressed_topic(name, role), COMPRESSED_TYPE,
                                                                        typestore=ts)
                infos = [c for c in reader.connections if roles.get(c.topic) == 'info']
                if distortion is not None and infos:  # the map needs K before the first image
                    for c, _, raw in reader.messages(connections=infos):
                        first = reader.deserialize(raw, c.msgtype)
                        maps['map'] = distortion_maps(images.camera_info_to_K(first, c.topic), distortion[0], D,
                                                      int(first.height), int(first.width))
                        break
                for c, log_ns, raw in reader.messages():
                    role = roles.get(c.topic)
                    if role is None or (role in ('color', 'depth', 'mask') and c.msgtype != IMAGE_TYPE):
                        writer.write(conns[(c.id, 'raw')], log_ns, raw)
                        continue
                    msg = reader.deserialize(raw, c.msgtype)
                    if role == 'info':
                        if distortion is not None:
                            msg.distortion_model, msg.d = distortion[0], D.copy()
                        writer.write(conns[(c.id, 'raw')], log_ns, ts.serialize_cdr(msg, c.msgtype))
                        continue
                    arr = (images.color_to_rgb if role == 'color' else
                           images.depth_to_metres if role == 'depth' else images.mask_to_bool)(msg, c.topic)
                    if distortion is not None:
                        arr = warp(arr, nearest=role != 'color')
                    enc = {'color': 'rgb8', 'depth': '16UC1' if msg.encoding != '32FC1' else '32FC1', 'mask': 'mono8'}
                    if (c.id, 'raw') in conns:
                        out = make_image_msg(ts, arr, enc[role], 0, '')
                        out.header = msg.header
                        writer.write(conns[(c.id, 'raw')], log_ns, ts.serialize_cdr(out, IMAGE_TYPE))
                    if (c.id, 'packed') in conns:
                        fmt, data = (jpeg_message(arr, jpeg_quality) if role == 'color'
                                     else images.compressed_depth_message(arr, depth_encoding))
                        m = Compressed(header=msg.header, format=fmt, data=np.frombuffer(data, np.uint8))
                        writer.write(conns[(c.id, 'packed')], log_ns, ts.serialize_cdr(m, COMPRESSED_TYPE))
        except (BagError, InputError):
            raise
        except Exception as err:
            raise BagError(f'bag {src} could not be transcoded ({type(err).__name__}: {err})') from err
    return Path(dst)


def compress_bag(src: str | Path, dst: str | Path, **kwargs: Any) -> Path:
    """``src`` with its colour and depth compressed as image_transport names them (:func:`transcode_bag`)."""
    return transcode_bag(src, dst, compress=True, **kwargs)
