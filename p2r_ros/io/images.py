"""sensor_msgs <-> numpy, in one place, for bags (rosbags messages) and the node (rclpy messages).

Both kinds of message share the field names of the ROS 2 definitions (``height``, ``width``,
``encoding``, ``is_bigendian``, ``step``, ``data``; CameraInfo ``k``; CompressedImage ``format``),
so every function here takes either. Like cv_bridge, ``step`` (row padding), ``is_bigendian``
and ``encoding`` are honoured, and what is not supported is refused with a clear error.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from p2r_ros.errors import InputError

COLOR_ENCODINGS = ('rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8')
DEPTH_ENCODINGS = ('16UC1', 'mono16', '32FC1')
MASK_ENCODINGS = ('mono8', '8UC1')

_CHANNELS = {
    'rgb8': (np.uint8, 3), 'bgr8': (np.uint8, 3), 'rgba8': (np.uint8, 4), 'bgra8': (np.uint8, 4),
    'mono8': (np.uint8, 1), '8UC1': (np.uint8, 1), 'mono16': (np.uint16, 1), '16UC1': (np.uint16, 1),
    '32FC1': (np.float32, 1),
}


def _raw_array(msg: Any, what: str) -> tuple[np.ndarray, str]:
    enc = str(msg.encoding)
    if enc not in _CHANNELS:
        msg_ = f'{what} has unsupported encoding {enc!r}; supported: {", ".join(_CHANNELS)}'
        raise InputError(msg_)
    dtype, ch = _CHANNELS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        msg_ = f'{what} is empty ({w}x{h} px)'
        raise InputError(msg_)
    itemsize = np.dtype(dtype).itemsize
    row = w * ch * itemsize
    if step < row:
        msg_ = f'{what} step {step} is smaller than width*channels*bytes = {row}; the message is malformed'
        raise InputError(msg_)
    buf = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if buf.size < step * h:
        msg_ = f'{what} holds {buf.size} bytes but step*height = {step * h}; the message is truncated'
        raise InputError(msg_)
    rows = buf[: step * h].reshape(h, step)[:, :row]
    big = bool(msg.is_bigendian)
    dt = np.dtype(dtype).newbyteorder('>' if big else '<') if itemsize > 1 else np.dtype(dtype)
    arr = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch) if ch > 1 else \
        np.ascontiguousarray(rows).view(dt).reshape(h, w)
    if itemsize > 1:
        arr = arr.astype(np.dtype(dtype).newbyteorder('='), copy=False)  # a copy only when byte-swapping
    return arr, enc


def label_image(msg: Any, what: str = 'label image') -> np.ndarray:
    """sensor_msgs/Image 16UC1/mono16 or mono8/8UC1 holding integer labels to ``(H, W) uint16``."""
    _require_encoding(msg, ('16UC1', 'mono16', 'mono8', '8UC1'), what, '16UC1 or mono8 labels', '')
    arr, _ = _raw_array(msg, what)
    return np.array(arr, np.uint16)


def _require_encoding(msg: Any, allowed: tuple[str, ...], what: str, expected: str, hint: str) -> None:
    if str(msg.encoding) not in allowed:
        msg_ = f'{what} has encoding {msg.encoding!r}, expected {expected}' + (f'; {hint}' if hint else '')
        raise InputError(msg_)


def color_to_rgb(msg: Any, what: str = 'colour image') -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) to ``(H, W, 3) uint8`` RGB."""
    _require_encoding(msg, COLOR_ENCODINGS, what, f'one of {", ".join(COLOR_ENCODINGS)}',
                      'check that the colour topic carries a colour image')
    arr, enc = _raw_array(msg, what)
    if enc == 'rgb8':
        return arr
    if enc == 'bgr8':
        return np.ascontiguousarray(arr[..., ::-1])
    if enc == 'rgba8':
        return np.ascontiguousarray(arr[..., :3])
    if enc == 'bgra8':
        return np.ascontiguousarray(arr[..., 2::-1])
    return np.repeat(arr[..., None], 3, axis=2)


def depth_to_metres(msg: Any, what: str = 'depth image') -> np.ndarray:
    """sensor_msgs/Image 16UC1/mono16 (millimetres) or 32FC1 (metres) to ``(H, W) float32`` metres.

    Zero stays zero and, like NaN and inf, means no return: :mod:`p2r_ros.core.geometry` treats it
    as invalid. Native-order 32FC1 comes back as a read-only view of the message buffer (no copy).
    """
    _require_encoding(msg, DEPTH_ENCODINGS, what, '16UC1 (mm) or 32FC1 (m)',
                      'check that the depth topic carries depth registered to colour')
    arr, enc = _raw_array(msg, what)
    if enc == '32FC1':
        return arr
    out = arr.astype(np.float32)
    out /= 1000.0
    return out


def mask_to_bool(msg: Any, what: str = 'agent mask') -> np.ndarray:
    """sensor_msgs/Image mono8 (non-zero on the agent) to ``(H, W) bool``."""
    _require_encoding(msg, MASK_ENCODINGS, what, 'mono8 (255 on agent pixels)', '')
    arr, _ = _raw_array(msg, what)
    return arr > 0


#: compressed_depth_image_transport's ConfigHeader before the PNG: the format (int32, 0 = INV_DEPTH) and its two
#: quantization parameters depthQuantA, depthQuantB (float32), little-endian as the publishing machine wrote them.
COMPRESSED_DEPTH_HEADER = struct.Struct('<iff')


def is_compressed_depth(fmt: str) -> bool:
    """Whether a CompressedImage of ``format`` ``fmt`` is compressed_depth_image_transport's (it names
    ``compressedDepth``)."""
    return 'compresseddepth' in str(fmt).lower()


def _compressed_depth_parts(msg: Any, what: str) -> tuple[str, float, float, np.ndarray]:
    """The encoding, depthQuantA, depthQuantB and the PNG bytes of a compressedDepth message."""
    fmt = str(msg.format)
    encoding, _, tail = fmt.partition(';')
    encoding, tail = encoding.strip(), tail.strip().lower()
    if 'rvl' in tail:
        msg_ = (f'{what} uses compressedDepth rvl ({fmt!r}), which is not supported; set the publisher\'s '
                'compressedDepth format parameter to png')
        raise InputError(msg_)
    if tail not in ('', 'compresseddepth', 'compresseddepth png'):
        msg_ = f'{what} has an unknown compressedDepth format {fmt!r}; expected "16UC1; compressedDepth png" or "32FC1; ..."'
        raise InputError(msg_)
    if encoding not in DEPTH_ENCODINGS:
        msg_ = f'{what} ({fmt!r}) holds {encoding!r} depth; compressedDepth carries 16UC1 (mm) or 32FC1 (m)'
        raise InputError(msg_)
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    n = COMPRESSED_DEPTH_HEADER.size
    if data.size <= n:
        msg_ = (f'{what} ({fmt!r}) holds {data.size} bytes, no more than its {n}-byte header; the message is '
                'truncated')
        raise InputError(msg_)
    _, qa, qb = COMPRESSED_DEPTH_HEADER.unpack_from(data)
    return encoding, float(qa), float(qb), data[n:]


def compressed_depth_to_metres(msg: Any, what: str = 'compressed depth image') -> np.ndarray:
    """A compressed_depth_image_transport message (``16UC1; compressedDepth png`` or ``32FC1; ...``) to
    ``(H, W) float32`` metres, decoded as that plugin decodes it.

    16UC1: a 16-bit PNG of millimetres behind the 12-byte header (0: no return). 32FC1: a 16-bit PNG of quantized
    inverse depth ``q = depthQuantA / z + depthQuantB``, so ``z = depthQuantA / (q - depthQuantB)`` (0: NaN).
    """
    encoding, qa, qb, png = _compressed_depth_parts(msg, what)
    img = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        got = 'nothing' if img is None else f'a {img.dtype} image of shape {img.shape}'
        msg_ = f'{what} ({msg.format!r}): the data after the header is not a 16-bit one-channel PNG (decoded to {got})'
        raise InputError(msg_)
    if encoding != '32FC1':
        out = img.astype(np.float32)
        out /= 1000.0
        return out
    if not (np.isfinite(qa) and np.isfinite(qb) and qa > 0):
        msg_ = f'{what} ({msg.format!r}) has a malformed header (depthQuantA {qa}, depthQuantB {qb})'
        raise InputError(msg_)
    q = img.astype(np.float32)
    with np.errstate(divide='ignore', invalid='ignore'):
        out = np.where(img > 0, np.float32(qa) / (q - np.float32(qb)), np.float32(np.nan)).astype(np.float32)
    return out


def compressed_depth_message(depth: np.ndarray, encoding: str = '16UC1', *, depth_max: float = 10.0,
                             depth_quantization: float = 100.0, png_level: int = 1) -> tuple[str, bytes]:
    """``(format, data)`` of the CompressedImage that compressed_depth_image_transport publishes for ``depth``.

    ``depth``: ``(H, W)`` metres (float; NaN, 0 or beyond ``depth_max``: no return), or uint16 millimetres for
    16UC1. ``depth_max`` and ``depth_quantization`` are the plugin's parameters of those names (defaults 10 m and
    100). For tests, bags and the simulator; the node only decodes.
    """
    d = np.asarray(depth)
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_level)]
    if encoding == '16UC1':
        if d.dtype == np.uint16:
            mm = d.copy()
        else:
            mm = np.rint(np.nan_to_num(np.asarray(d, np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0))
            mm = np.where((mm < 0) | (mm > 65535), 0, mm).astype(np.uint16)
        mm[mm > np.uint16(depth_max * 1000.0)] = 0
        qa = qb = 0.0
        img = mm
    elif encoding == '32FC1':
        qa = float(np.float32(depth_quantization * (depth_quantization + 1.0)))
        qb = float(np.float32(1.0 - qa / depth_max))
        z = np.asarray(d, np.float32)
        with np.errstate(divide='ignore', invalid='ignore'):
            inv = np.float32(qa) / z + np.float32(qb)
        ok = (z > 0) & (z < depth_max) & np.isfinite(inv)
        img = np.where(ok, np.clip(inv, 0, 65535), 0).astype(np.uint16)  # truncated, as the C++ cast does
    else:
        raise InputError(f'compressedDepth encodes 16UC1 or 32FC1, not {encoding!r}')
    good, png = cv2.imencode('.png', img, params)
    if not good:
        raise InputError('the depth image could not be encoded as PNG')
    return f'{encoding}; compressedDepth png', COMPRESSED_DEPTH_HEADER.pack(0, qa, qb) + png.tobytes()


def compressed_to_array(msg: Any, what: str = 'compressed image') -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg/png) to ``(H, W, 3) uint8`` RGB or ``(H, W)`` for mono/16-bit."""
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if is_compressed_depth(msg.format):
        msg_ = (f'{what} is compressedDepth ({msg.format!r}), a depth image; it is read on the depth topic '
                '(depth_transport compressedDepth)')
        raise InputError(msg_)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        msg_ = f'{what} ({msg.format!r}) could not be decoded; the data is not a valid JPEG/PNG'
        raise InputError(msg_)
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[..., :3]
        img = np.ascontiguousarray(img[..., ::-1])  # OpenCV decodes to BGR
    return img


def compressed_color_to_rgb(msg: Any, what: str = 'compressed colour image') -> np.ndarray:
    img = compressed_to_array(msg, what)
    if img.ndim == 2:
        if img.dtype != np.uint8:
            msg_ = f'{what} decodes to a {img.dtype} mono image; expected a colour image'
            raise InputError(msg_)
        img = np.repeat(img[..., None], 3, axis=2)
    return img


#: CameraInfo distortion models that :class:`CameraModel` removes (sensor_msgs/distortion_models.hpp names), and
#: how many coefficients each takes (OpenCV's order: k1 k2 p1 p2 k3 [k4 k5 k6]; equidistant: k1 k2 k3 k4).
DISTORTION_MODELS = {'plumb_bob': 5, 'rational_polynomial': 8, 'equidistant': 4}


@dataclass
class CameraModel:
    """A camera_info's intrinsics and lens distortion; :meth:`rectify` removes the distortion from a frame's images.

    ``K`` is kept as the rectified images' intrinsics (the pinhole model every lift and projection uses), as
    image_proc's rectify keeps it. ``D`` all zero (or no model) is a pinhole camera: nothing is remapped.
    """

    K: np.ndarray
    model: str = ''
    D: np.ndarray | None = None
    _maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] | None = None

    @property
    def distorted(self) -> bool:
        return self.D is not None and bool(np.any(self.D != 0))

    def _map(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        if self._maps is None:
            self._maps = {}
        if (h, w) not in self._maps:
            if self.model == 'equidistant':
                m = cv2.fisheye.initUndistortRectifyMap(self.K, self.D[:4], np.eye(3), self.K, (w, h), cv2.CV_32FC1)
            else:
                m = cv2.initUndistortRectifyMap(self.K, self.D, None, self.K, (w, h), cv2.CV_32FC1)
            self._maps[(h, w)] = m
        return self._maps[(h, w)]

    def rectify(self, img: np.ndarray | None, *, nearest: bool = False) -> np.ndarray | None:
        """``img`` as a pinhole camera of intrinsics ``K`` would see it (colour bilinear; depth and masks with
        ``nearest``, so that no depth mixes two surfaces). Pixels that map outside the image are 0 (no return)."""
        if img is None or not self.distorted:
            return img
        return remap_image(img, self._map(*img.shape[:2]), nearest=nearest)


def remap_image(img: np.ndarray, maps: tuple[np.ndarray, np.ndarray], *, nearest: bool) -> np.ndarray:
    """``cv2.remap`` of a colour, depth or bool image by ``(map_x, map_y)``: bilinear, or ``nearest`` (depth, masks);
    pixels that map outside the image are 0."""
    src = img.astype(np.uint8) if img.dtype == bool else img
    out = cv2.remap(src, *maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0)
    return out > 0 if img.dtype == bool else out


def camera_model(msg: Any, what: str = 'camera_info') -> CameraModel:
    """sensor_msgs/CameraInfo to a :class:`CameraModel`: ``k`` (checked by :func:`checked_K`) and its distortion.

    An unknown ``distortion_model`` with non-zero ``d`` is refused: the pixels could not be lifted right.
    """
    K = checked_K(getattr(msg, 'k', None), what)
    model = str(getattr(msg, 'distortion_model', '') or '')
    d = np.asarray(getattr(msg, 'd', None) if getattr(msg, 'd', None) is not None else [], np.float64).ravel()
    if not d.size or not np.any(d != 0):
        return CameraModel(K, model)
    if model not in DISTORTION_MODELS:
        msg_ = (f'{what} has distortion model {model!r} with coefficients {d.tolist()}; supported: '
                f'{", ".join(DISTORTION_MODELS)}. Rectify the images first (image_proc) and publish their camera_info')
        raise InputError(msg_)
    if not np.isfinite(d).all():
        raise InputError(f'{what} has non-finite distortion coefficients {d.tolist()}')
    n = DISTORTION_MODELS[model]
    D = np.zeros(n)
    D[:min(n, d.size)] = d[:n]
    return CameraModel(K, model, D)


def camera_info_to_K(msg: Any, what: str = 'camera_info') -> np.ndarray:
    """sensor_msgs/CameraInfo to its ``(3, 3) float64`` intrinsics ``k`` (checked by :func:`checked_K`)."""
    return checked_K(getattr(msg, 'k', None), what)


def checked_K(k: Any, what: str = 'camera_info') -> np.ndarray:
    """``k`` (9 numbers, row-major, or a 3x3) as a ``(3, 3) float64`` pinhole matrix; :class:`InputError` unless
    it is finite with positive focal lengths (an uncalibrated camera sends all zeros)."""
    try:
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        msg_ = f'{what} has no 3x3 K (got {np.shape(k) if k is not None else None}); publish the calibrated K'
        raise InputError(msg_) from None
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        msg_ = f'{what} has an unusable K {K.ravel().tolist()}; calibrate the camera (fx, fy > 0)'
        raise InputError(msg_)
    return K


def image_fields(arr: np.ndarray, encoding: str) -> dict[str, Any]:
    """Fields of a sensor_msgs/Image holding ``arr`` (little-endian, no padding).

    ``rgb8``: ``(H, W, 3) uint8``; ``mono8``: ``(H, W) uint8`` or bool; ``16UC1``: ``(H, W)`` metres
    given as float (converted to millimetres, NaN to 0) or uint16 mm; ``32FC1``: ``(H, W)`` metres.
    """
    if encoding == 'rgb8' or encoding == 'bgr8':
        data = np.ascontiguousarray(arr, dtype=np.uint8)
        step = data.shape[1] * 3
    elif encoding == 'mono8':
        data = np.ascontiguousarray(arr.astype(np.uint8) * (255 if arr.dtype == bool else 1))
        step = data.shape[1]
    elif encoding == '16UC1':
        if arr.dtype == np.uint16:
            data = np.ascontiguousarray(arr)
        else:
            mm = np.nan_to_num(np.asarray(arr, np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
            mm[(mm < 0) | (mm > 65535)] = 0.0  # out of range: "no return", as depth cameras report it
            data = np.rint(mm).astype('<u2')
        step = data.shape[1] * 2
    elif encoding == '32FC1':
        data = np.ascontiguousarray(arr, dtype='<f4')
        step = data.shape[1] * 4
    else:
        msg = f'cannot write encoding {encoding!r}; use rgb8, bgr8, mono8, 16UC1 or 32FC1'
        raise InputError(msg)
    return {'height': int(data.shape[0]), 'width': int(data.shape[1]), 'encoding': encoding,
            'is_bigendian': 0, 'step': int(step), 'data': data.tobytes()}


# -- serialized (CDR) sensor_msgs/Image, for raw subscriptions ----------------------------------

@dataclass
class RawImage:
    """A sensor_msgs/Image read straight from its CDR bytes; ``data`` is a view, not a copy.

    Has the fields the converters above read (``height``, ``width``, ``encoding``,
    ``is_bigendian``, ``step``, ``data``) plus ``stamp_ns`` and ``frame_id``.
    """

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: memoryview


@dataclass
class RawCompressed:
    """A sensor_msgs/CompressedImage read straight from its CDR bytes (``data`` is a view, not a copy): what the
    converters above read (``format``, ``data``) plus ``stamp_ns``, ``frame_id`` and the image's ``height`` and
    ``width`` read from the PNG or JPEG header (0 where the header does not say)."""

    stamp_ns: int
    frame_id: str
    format: str
    data: memoryview
    height: int = 0
    width: int = 0


class _CdrReader:
    """Reads a plain-CDR message's fields in order (``uint32()``, ``string()``, ``octet()``; ``need(k)``; ``pos``)."""

    __slots__ = ('mv', 'n', 'u32', 'pos', 'what', 'msgtype')

    def __init__(self, buf: bytes | memoryview, what: str, msgtype: str) -> None:
        mv = memoryview(buf).cast('B')
        if len(mv) < 4 or mv[0] != 0 or mv[1] not in (0, 1):
            msg = f'{what}: not a plain-CDR serialized {msgtype} (encapsulation {bytes(mv[:4]).hex()})'
            raise InputError(msg)
        self.mv, self.n, self.what, self.msgtype = mv, len(mv), what, msgtype
        self.u32 = _U32[mv[1]]
        self.pos = 4  # CDR alignment counts from after the 4-byte encapsulation header

    def need(self, k: int) -> None:
        if self.pos + k > self.n:
            raise InputError(f'{self.what}: serialized {self.msgtype} ends after {self.n} bytes; the message is '
                             'truncated')

    def uint32(self) -> int:
        self.pos += (-(self.pos - 4)) % 4
        self.need(4)
        v = self.u32.unpack_from(self.mv, self.pos)[0]
        self.pos += 4
        return v

    def string(self) -> str:
        k = self.uint32()
        self.need(k)
        s = bytes(self.mv[self.pos:self.pos + k]).split(b'\0', 1)[0].decode('utf-8', 'replace')
        self.pos += k
        return s

    def octet(self) -> int:
        self.need(1)
        self.pos += 1
        return self.mv[self.pos - 1]


_U32 = {0: struct.Struct('>I'), 1: struct.Struct('<I')}  # by the encapsulation's byte-order flag


def _stamp(r: Any) -> int:
    sec = r.uint32()
    sec = sec - (1 << 32) if sec >= 1 << 31 else sec  # int32
    return sec * 1_000_000_000 + r.uint32()


def image_from_cdr(buf: bytes | memoryview, what: str = 'image') -> RawImage:
    """Parse a serialized ``sensor_msgs/msg/Image`` (plain CDR, either byte order) without copying its pixels.

    rclpy's own deserialisation copies the pixel buffer into an ``array.array`` and builds the
    message object on the executor thread; for 640x480 RGB-D that is most of a frame's receive cost.

    Raises:
        InputError: the bytes are not a complete CDR Image.
    """
    r = _CdrReader(buf, what, 'sensor_msgs/Image')
    mv = r.mv
    stamp_ns = _stamp(r)
    frame_id = r.string()
    height, width = r.uint32(), r.uint32()
    encoding = r.string()
    is_bigendian = r.octet()
    step = r.uint32()
    size = r.uint32()
    r.need(size)
    return RawImage(stamp_ns=stamp_ns, frame_id=frame_id, height=height, width=width, encoding=encoding,
                    is_bigendian=is_bigendian, step=step, data=mv[r.pos:r.pos + size])


def compressed_from_cdr(buf: bytes | memoryview, what: str = 'compressed image') -> RawCompressed:
    """Parse a serialized ``sensor_msgs/msg/CompressedImage`` without copying or decoding its data; its size comes
    from the PNG or JPEG header (for compressedDepth, the PNG's behind the 12-byte header)."""
    r = _CdrReader(buf, what, 'sensor_msgs/CompressedImage')
    mv = r.mv
    stamp_ns = _stamp(r)
    frame_id = r.string()
    fmt = r.string()
    size = r.uint32()
    r.need(size)
    return _raw_compressed(stamp_ns, frame_id, fmt, mv[r.pos:r.pos + size])


def _raw_compressed(stamp_ns: int, frame_id: str, fmt: str, data: memoryview) -> RawCompressed:
    """A :class:`RawCompressed` with its size from the PNG or JPEG header (compressedDepth: behind its header)."""
    skip = COMPRESSED_DEPTH_HEADER.size if is_compressed_depth(fmt) else 0
    h, w = encoded_size(data[skip:])
    return RawCompressed(stamp_ns=stamp_ns, frame_id=frame_id, format=fmt, data=data, height=h, width=w)


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def encoded_size(data: bytes | memoryview) -> tuple[int, int]:
    """``(height, width)`` of a PNG or JPEG from its header (the JPEG's frame marker), ``(0, 0)`` where it does not
    say; nothing is decoded."""
    b = memoryview(data).cast('B')
    if len(b) >= 24 and bytes(b[:8]) == b'\x89PNG\r\n\x1a\n' and bytes(b[12:16]) == b'IHDR':
        w, h = struct.unpack_from('>II', b, 16)
        return int(h), int(w)
    if len(b) < 4 or b[0] != 0xFF or b[1] != 0xD8:
        return 0, 0
    i = 2
    while i + 9 <= len(b):
        if b[i] != 0xFF:
            return 0, 0
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_SOF:
            h, w = struct.unpack_from('>HH', b, i + 5)
            return int(h), int(w)
        i += 2 + struct.unpack_from('>H', b, i + 2)[0]
    return 0, 0


def compressed_message(msg: Any, what: str = 'compressed image') -> RawCompressed:
    """A CompressedImage message object (rclpy's or rosbags') as a :class:`RawCompressed`."""
    header = getattr(msg, 'header', None)
    if header is None or not hasattr(msg, 'format') or not hasattr(msg, 'data'):
        raise InputError(f'{what}: not a sensor_msgs/CompressedImage (it has no header, format or data)')
    data = memoryview(bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray, memoryview, np.ndarray))
                      else msg.data).cast('B')
    return _raw_compressed(int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec), str(header.frame_id),
                           str(msg.format), data)


def check_same_size(arr: np.ndarray, rgb: np.ndarray, role: str, topic: str, color_topic: str) -> None:
    """Refuse a depth image (or mask) of another size than colour's: it is not registered to colour. For depth, the
    reason names the aligned topic of the driver whose colour topic this is."""
    if arr.shape[:2] == rgb.shape[:2]:
        return
    from p2r_ros.io.presets import aligned_depth_hint

    hint = aligned_depth_hint(color_topic) if role == 'depth' else ''
    msg = (f'{topic} is {arr.shape[1]}x{arr.shape[0]} px but {color_topic} is {rgb.shape[1]}x{rgb.shape[0]} px: it is '
           f'not registered to colour' + ('; subscribe to the depth aligned to colour' +
                                         (f' ({hint})' if hint else ' (depth_image_proc register)')
                                         if role == 'depth' else ''))
    raise InputError(msg)


def check_registered(depth_frame: str, color_frame: str, depth_topic: str, color_topic: str) -> None:
    """Refuse depth in another optical frame than colour's (a driver's unaligned depth): its pixels are not colour's.

    Equal frame ids, or either unknown (''), pass.
    """
    a, b = depth_frame.strip().lstrip('/'), color_frame.strip().lstrip('/')
    if a and b and a != b:
        from p2r_ros.io.presets import aligned_depth_hint

        hint = aligned_depth_hint(color_topic)
        msg = (f'depth on {depth_topic} is in frame {a!r} but colour on {color_topic} is in {b!r}: it is not registered '
               'to colour; subscribe to the depth aligned to colour' + (f' ({hint})' if hint else '') +
               ' or register it (depth_image_proc register)')
        raise InputError(msg)
