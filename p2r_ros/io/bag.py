"""Reading frames out of rosbag2 bags (MCAP or SQLite), and writing reward topics into bags.

Reading uses ``rosbags`` (no ROS install needed). Colour images drive the frames; depth, agent
mask and camera_info are paired to each colour image by header stamp within a tolerance. What
is wrong with a bag is reported naming the bag and the topic: a missing colour topic, or a bag
that cannot be opened, raises :class:`BagError`; a missing or unusable optional topic (depth,
mask, camera_info) is recorded in :attr:`BagFrameReader.problems` and the frames are read
without it; a bag truncated part-way yields every frame that could be read, and says so in its problems.
"""

from __future__ import annotations

import contextlib
import hashlib
import struct
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from p2r_ros.core.types import Frame
from p2r_ros.errors import BagError, InputError
from p2r_ros.io import images
from p2r_ros.io.sync import DEFAULT_TOLERANCE_S, PairedFrame, StampPairer

IMAGE_TYPE = 'sensor_msgs/msg/Image'
COMPRESSED_TYPE = 'sensor_msgs/msg/CompressedImage'
TF_TYPE = 'tf2_msgs/msg/TFMessage'
#: The bag topic of static transforms, where a recording keeps its cameras' poses.
TF_STATIC_TOPIC = '/tf_static'
INFO_TYPE = 'sensor_msgs/msg/CameraInfo'


#: Which of a camera stream's transports a bag reader reads where the bag has both: ``auto`` (raw where there is
#: raw), ``raw`` or ``compressed`` (image_transport's ``<topic>/compressed`` and ``<topic>/compressedDepth``).
TRANSPORTS = ('auto', 'raw', 'compressed')
#: image_transport's subtopic of a compressed stream, by pairing role.
COMPRESSED_SUBTOPIC = {'color': 'compressed', 'depth': 'compressedDepth', 'mask': 'compressed'}


def compressed_topic(topic: str, role: str) -> str:
    """image_transport's compressed subtopic of a stream's raw ``topic`` (``<topic>/compressed``,
    ``<topic>/compressedDepth`` for depth)."""
    return f'{topic.rstrip("/")}/{COMPRESSED_SUBTOPIC[role]}'


@dataclass(frozen=True)
class CameraTopics:
    """Topic names of a camera: in a bag ("" turns an optional one off), or live (as resolved, for messages).

    ``transport`` (bags): where a stream is in the bag raw and compressed too, which one is read (:data:`TRANSPORTS`).
    """

    color: str = '/camera/color/image_raw'
    depth: str = '/camera/depth/image_raw'
    camera_info: str = '/camera/color/camera_info'
    agent_mask: str = '/camera/agent_mask'
    transport: str = 'auto'

    def of(self, role: str) -> str:
        """The topic of a pairing role: 'color', 'depth', 'mask' or 'info'."""
        return {'color': self.color, 'depth': self.depth, 'mask': self.agent_mask, 'info': self.camera_info}[role]


def typestore() -> Any:
    """The ROS 2 Jazzy message types of rosbags."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@contextlib.contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """A rosbags ``AnyReader`` of the bag at ``path``, open for the ``with`` block; a missing or broken bag
    raises :class:`BagError` naming it."""
    from rosbags.highlevel import AnyReader

    p = Path(path)
    if not p.exists():
        msg = f'bag {p} does not exist'
        raise BagError(msg)
    reader = AnyReader([p], default_typestore=typestore())
    try:
        reader.open()
    except Exception as err:  # rosbags raises several unrelated types for broken bags
        msg = f'bag {p} cannot be opened ({type(err).__name__}: {err})'
        raise BagError(msg) from err
    try:
        yield reader
    finally:
        reader.close()


def is_bag(path: str | Path) -> bool:
    """A rosbag2 directory (with ``metadata.yaml``) or a bare ``.mcap`` file."""
    p = Path(path)
    return (p.is_dir() and (p / 'metadata.yaml').is_file()) or (p.is_file() and p.suffix == '.mcap')


@dataclass
class FoundBags:
    """What :func:`search_bags` found: ``bags`` in the order given (each once), and the paths that hold
    none, each with the reason (``unusable``: ``(path, reason)``), and paths given more than once (``repeated``)."""

    bags: list[Path]
    unusable: list[tuple[str, str]]
    repeated: list[str]


def _bags_below(folder: Path) -> list[Path]:
    """The bags below ``folder``, sorted: directories with ``metadata.yaml``, and ``.mcap`` files outside them."""
    dirs = {m.parent for m in folder.rglob('metadata.yaml')}
    bare = {m for m in folder.rglob('*.mcap') if m.is_file() and not any(d in m.parents for d in dirs)}
    return sorted(dirs | bare)


def search_bags(paths: Sequence[str | Path]) -> FoundBags:
    """Expand each path: a bag stays, a folder contributes the bags below it (sorted); a path that is no bag and
    holds none is reported with the reason, not raised, so that the others can be scored."""
    found = FoundBags([], [], [])
    seen: set[Path] = set()
    for raw in paths:
        p = Path(raw)
        if is_bag(p):
            bags = [p]
        elif p.is_dir():
            bags = _bags_below(p)
            if not bags:
                found.unusable.append((str(p), f'{p} is a folder without a rosbag2 bag (no metadata.yaml and no .mcap '
                                                'below it)'))
        elif p.is_file():
            found.unusable.append((str(p), f'{p} is a file but not a rosbag2 bag ({p.stat().st_size} bytes); pass a '
                                           'bag directory (with metadata.yaml), an .mcap file, or a folder of bags'))
            bags = []
        else:
            found.unusable.append((str(p), f'{p} does not exist; pass rosbag2 bag directories or folders of bags'))
            bags = []
        for b in bags:
            key = b.resolve()
            if key in seen:
                found.repeated.append(str(b))
                continue
            seen.add(key)
            found.bags.append(b)
    return found


def find_bags(paths: Sequence[str | Path]) -> list[Path]:
    """:func:`search_bags`, strict: the bags, or :class:`BagError` for the first path that holds none."""
    found = search_bags(paths)
    if found.unusable:
        raise BagError(found.unusable[0][1])
    return found.bags


def bag_metadata(path: str | Path) -> dict[str, Any]:
    """The bag's ``metadata.yaml`` ``rosbag2_bagfile_information`` mapping ({} for a bare .mcap)."""
    import yaml

    p = Path(path)
    meta = p / 'metadata.yaml'
    if not meta.is_file():
        return {}
    try:
        data = yaml.safe_load(meta.read_text()) or {}
    except yaml.YAMLError as err:
        msg = f'bag {p}: metadata.yaml is not valid YAML ({err})'
        raise BagError(msg) from err
    return data.get('rosbag2_bagfile_information', {}) or {}


def bag_custom_data(path: str | Path) -> dict[str, str]:
    """``custom_data`` of the bag's metadata (the sim recorder stores its episode parameters there)."""
    return dict(bag_metadata(path).get('custom_data') or {})


def source_hash(path: str | Path) -> str:
    """sha256 over a file, or over the storage files of a bag directory (names and bytes)."""
    p = Path(path)
    h = hashlib.sha256()
    files = [p] if p.is_file() else sorted(f for f in p.iterdir() if f.is_file() and f.suffix in ('.mcap', '.db3'))
    for f in files:
        h.update(f.name.encode())
        with f.open('rb') as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b''):
                h.update(chunk)
    return h.hexdigest()


#: std_msgs scalar types read straight from their CDR bytes (struct format of the value; the value
#: sits right after the 4-byte encapsulation header in all of them).
_SCALAR_FORMATS = {'std_msgs/msg/Float32': 'f', 'std_msgs/msg/Float64': 'd', 'std_msgs/msg/Bool': '?',
                   'std_msgs/msg/Int32': 'i', 'std_msgs/msg/Int64': 'q', 'std_msgs/msg/UInt8': 'B',
                   'std_msgs/msg/Int8': 'b', 'std_msgs/msg/UInt32': 'I'}


def scalar_from_cdr(raw: bytes | memoryview, msgtype: str) -> float | None:
    """The ``data`` of a serialized std_msgs scalar message, or None for another type (then deserialize).

    A general deserializer costs tens of microseconds a message; a rescoring pass reads a reward and a
    success flag for every frame.
    """
    fmt = _SCALAR_FORMATS.get(msgtype)
    if fmt is None or len(raw) < 4 + struct.calcsize(fmt):
        return None
    order = '<' if raw[1] & 1 else '>'  # encapsulation kind 0x0001 (CDR_LE) or 0x0000 (CDR_BE)
    return float(struct.unpack_from(order + fmt, raw, 4)[0])


def _stamp_ns(msg: Any, fallback: int) -> int:
    header = getattr(msg, 'header', None)
    if header is None:
        return fallback
    st = header.stamp
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    return ns if ns > 0 else fallback


class BagFrameReader:
    """Frames of one camera in a bag, paired by stamp.

    Use as a context manager; :meth:`frames` is a generator. :attr:`problems` collects
    messages about optional topics that are missing or unusable.
    """

    def __init__(self, path: str | Path, topics: CameraTopics = CameraTopics(), *,
                 tolerance_s: float = DEFAULT_TOLERANCE_S,
                 use_depth: bool = True, use_agent_mask: bool = True, scalar_topics: Sequence[str] = (),
                 tf_topic: str = TF_STATIC_TOPIC, undistort: bool = True) -> None:
        self.path = Path(path)
        #: Rectify every frame whose camera_info has lens distortion (:class:`p2r_ros.io.images.CameraModel`).
        self.undistort = undistort
        self.tf_topic = tf_topic
        #: ``(4, 4)`` the colour camera's optical frame in the root of the bag's ``tf_topic`` tree (its header's
        #: frame_id resolved), or None; set by :meth:`frames` and given to every frame.
        self.camera_pose: np.ndarray | None = None
        #: The root frame that :attr:`camera_pose` is expressed in, and the colour frame it is the pose of
        #: ('' while unknown).
        self.pose_root = self.pose_frame = ''
        #: The colour images' ``header.frame_id`` (the first one's; '' while unknown), given to every frame.
        self.camera_frame = ''
        self.topics = topics
        self.tolerance_ns = int(tolerance_s * 1e9)
        self.use_depth = use_depth and bool(topics.depth)
        self.use_mask = use_agent_mask and bool(topics.agent_mask)
        self.problems: list[str] = []
        #: ``{topic: [(log time ns, value), ...]}`` of the std_msgs scalar ``scalar_topics``, filled
        #: by :meth:`frames` in the same pass as the images (an absent topic stays []).
        self.scalars: dict[str, list[tuple[int, float]]] = {name: [] for name in scalar_topics}
        self._reader: Any = None
        self.frame_count = 0
        #: True when the bag ended mid-record (a recording cut short): :meth:`frames` gave what came before.
        self.truncated = False
        self._paired = {'depth': 0, 'mask': 0}  # frames that got each companion

    def __enter__(self) -> BagFrameReader:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        from rosbags.highlevel import AnyReader

        if not self.path.exists():
            msg = f'bag {self.path} does not exist'
            raise BagError(msg)
        try:
            self._reader = AnyReader([self.path], default_typestore=typestore())
            self._reader.open()
        except Exception as err:  # rosbags raises several unrelated types for broken bags
            self._reader = None
            mcaps = [self.path] if self.path.suffix == '.mcap' else sorted(self.path.glob('*.mcap'))
            if len(mcaps) == 1 and mcaps[0].stat().st_size == 0:
                msg = f'bag {self.path} cannot be opened: the file is empty (0 bytes); the recording holds nothing'
                raise BagError(msg) from err
            if len(mcaps) != 1:
                msg = f'bag {self.path} cannot be opened ({type(err).__name__}: {err}); it is corrupt or truncated'
                raise BagError(msg) from err
            # No summary section (a recording cut short): stream the records that are there.
            self._reader = StreamingMcap(mcaps[0])
            self._problem(f'cannot be indexed ({type(err).__name__}: {err}); reading it record by record')

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def _problem(self, text: str) -> None:
        line = f'bag {self.path}: {text}'
        if line not in self.problems:
            self.problems.append(line)

    def _connections(self, topic: str) -> list[Any]:
        return [c for c in self._reader.connections if c.topic == topic]

    def _stream(self, role: str) -> tuple[str, list[Any]]:
        """The topic and connections of a camera stream: its topic as given, or image_transport's compressed
        subtopic of it (``<topic>/compressed``, ``<topic>/compressedDepth``), as ``topics.transport`` prefers."""
        topic = self.topics.of(role)
        raw = self._connections(topic)
        sub = compressed_topic(topic, role)
        packed = [c for c in self._connections(sub) if c.msgtype == COMPRESSED_TYPE]
        pick = self.topics.transport
        if pick == 'raw' or not packed or (pick == 'auto' and raw):
            return topic, raw
        return sub, packed

    @property
    def topic_names(self) -> list[str]:
        return sorted({c.topic for c in self._reader.connections})

    def frames(self) -> Iterator[Frame]:
        """Yield paired frames in colour-stamp order."""
        if self._reader is None:
            self.open()
        given = self.topics
        color_topic, color = self._stream('color')
        if not color:
            sub = '' if given.transport == 'raw' else f' (nor {compressed_topic(given.color, "color")})'
            msg = (f'bag {self.path} has no topic {given.color}{sub}; its topics are '
                   f'{", ".join(self.topic_names) or "none"}. Pass the colour topic with --color-topic')
            raise BagError(msg)
        depth_topic, depth = self._stream('depth') if self.use_depth else (given.depth, [])
        # From here on the topics are those read (messages and problems name them).
        self.topics = t = replace(given, color=color_topic, depth=depth_topic)
        if color[0].msgtype not in (IMAGE_TYPE, COMPRESSED_TYPE):
            msg = f'bag {self.path}: topic {t.color} is {color[0].msgtype}, expected sensor_msgs/msg/Image or CompressedImage'
            raise BagError(msg)
        wanted = list(color)
        mask = self._connections(t.agent_mask) if self.use_mask else []
        info = self._connections(t.camera_info) if t.camera_info else []
        if self.use_depth and not depth:
            self._problem(f'no depth topic {t.depth}; frames are read without depth (2-D points)')
        if self.use_mask and not mask:
            self._problem(f'no agent mask topic {t.agent_mask}; frames are read without masks')
        if depth and not info:
            self._problem(f'depth on {t.depth} but no camera_info on {t.camera_info}; depth cannot be '
                          'lifted to 3-D without intrinsics and is ignored')
            depth = []
        scalar = [c for c in self._reader.connections if c.topic in self.scalars]
        wanted += depth + mask + info + scalar
        roles = {c.id: role for role, conns in (('color', color), ('depth', depth), ('mask', mask), ('info', info),
                                                ('scalar', scalar)) for c in conns}
        cdr = isinstance(self._reader, StreamingMcap) or bool(getattr(self._reader, 'is2', False))  # ROS 2
        transforms = self._transforms()
        pose_pending = bool(transforms)
        pairer = StampPairer(depth=bool(depth), mask=bool(mask), info=bool(depth), tolerance_ns=self.tolerance_ns,
                             unpaired='keep', history=64, backlog=None)
        try:
            for conn, log_ns, raw in self._reader.messages(connections=wanted):
                role = roles[conn.id]
                if role == 'scalar' and cdr and (value := scalar_from_cdr(raw, conn.msgtype)) is not None:
                    self.scalars[conn.topic].append((int(log_ns), value))
                    continue
                try:
                    msg = self._reader.deserialize(raw, conn.msgtype)
                except Exception as err:
                    self._problem(f'a message on {conn.topic} could not be decoded ({err}); skipped')
                    continue
                if role == 'scalar':
                    self.scalars[conn.topic].append((int(log_ns), float(msg.data)))
                    continue
                if role == 'color' and not self.camera_frame:
                    self.camera_frame = str(msg.header.frame_id).lstrip('/')
                if role == 'color' and pose_pending:
                    pose_pending = False
                    self._resolve_pose(transforms, str(msg.header.frame_id))
                try:
                    if role == 'depth':
                        images.check_registered(str(msg.header.frame_id), self.camera_frame, t.depth, t.color)
                    payload = self._convert(role, conn, msg)
                except InputError as err:
                    self._problem(f'{err}; those messages are skipped')
                    continue
                for paired in pairer.add(role, _stamp_ns(msg, log_ns), payload):
                    yield self._frame(paired)
        except BagError:
            raise
        except GeneratorExit:
            raise
        except Exception as err:  # the cut: what came before it stands
            self.truncated = True
            self._problem(f'truncated or corrupt after {self.frame_count + pairer.waiting} frames on {t.color} '
                          f'({type(err).__name__}: {err}); the frames before the cut are read, the rest is lost')
        for paired in pairer.flush():
            yield self._frame(paired)
        self._none_had(('depth', depth), ('mask', mask))

    def _none_had(self, *streams: tuple[str, list[Any]]) -> None:
        """Where a stream was read but no frame got it, say so (not that "some frames" lack it)."""
        t, tol = self.topics, self.tolerance_ns
        for role, conns in streams:
            if not conns or not self.frame_count or self._paired[role]:
                continue
            some = f'bag {self.path}: {self._some_lack(role)}'
            self.problems = [p for p in self.problems if p != some]
            self._problem(f'no frame on {t.color} has {role}: no message on {t.of(role)} could be paired with one '
                          f'(within {tol / 1e9:.3f} s)')

    def _some_lack(self, role: str) -> str:
        """The problem of frames that found no ``role`` ('depth' or 'mask') to pair with."""
        t = self.topics
        return f'some frames on {t.color} have no {role} within {self.tolerance_ns / 1e9:.3f} s on {t.of(role)}'

    def _transforms(self) -> list[tuple[str, str, np.ndarray]]:
        """The ``(parent, child, parent_T_child)`` edges on :attr:`tf_topic` (read ahead of the frames)."""
        from p2r_ros.core.views import transform_matrix

        conns = self._connections(self.tf_topic) if self.tf_topic else []
        edges = []
        if not conns or conns[0].msgtype != TF_TYPE:
            return edges
        try:
            for _, _, raw in self._reader.messages(connections=conns):
                for tf in self._reader.deserialize(raw, TF_TYPE).transforms:
                    edges.append((str(tf.header.frame_id), str(tf.child_frame_id), transform_matrix(tf.transform)))
        except InputError as err:
            self._problem(f'{self.tf_topic} holds an unusable transform ({err}); the camera pose is unknown')
            return []
        except Exception as err:  # a cut in the bag: the frames pass reports it
            self._problem(f'{self.tf_topic} could not be read ({type(err).__name__}: {err}); the camera pose is '
                          'unknown')
            return []
        return edges

    def _resolve_pose(self, transforms: list[tuple[str, str, np.ndarray]], frame_id: str) -> None:
        from p2r_ros.core.views import resolve_frame

        try:
            found = resolve_frame(transforms, frame_id)
        except InputError as err:
            self._problem(f'{self.tf_topic}: {err}; the camera pose is unknown')
            return
        if found is None:
            names = sorted({c for _, c, _ in transforms})
            self._problem(f'{self.tf_topic} has no transform to the colour frame {frame_id!r} (it has '
                          f'{", ".join(names)}); the camera pose is unknown')
            return
        (self.pose_root, self.camera_pose), self.pose_frame = found, frame_id.lstrip('/')

    @staticmethod
    def _convert(role: str, conn: Any, msg: Any) -> Any:
        """A decoded message of ``role`` as the array (or K) that a :class:`Frame` holds."""
        compressed = conn.msgtype == COMPRESSED_TYPE
        if role == 'color':
            return (images.compressed_color_to_rgb(msg, conn.topic) if compressed
                    else images.color_to_rgb(msg, conn.topic))
        if role == 'depth':
            if compressed:
                return images.compressed_depth_to_metres(msg, conn.topic) if images.is_compressed_depth(msg.format) \
                    else images.compressed_to_array(msg, conn.topic).astype(np.float32) / 1000.0
            return images.depth_to_metres(msg, conn.topic)
        if role == 'mask':
            return (images.compressed_to_array(msg, conn.topic) > 0 if compressed
                    else images.mask_to_bool(msg, conn.topic))
        return images.camera_model(msg, conn.topic)

    def _frame(self, paired: PairedFrame) -> Frame:
        """The :class:`Frame` of a paired colour image; what could not be paired is a problem."""
        t = self.topics
        rgb = paired.color
        model: images.CameraModel | None = paired.info
        rectify = self.undistort and model is not None and model.distorted
        frame = Frame(rgb=model.rectify(rgb) if rectify else rgb, K=None if model is None else model.K,
                      stamp_ns=paired.stamp_ns, camera_pose=self.camera_pose, camera_frame=self.camera_frame)
        for role, topic in (('depth', t.depth), ('mask', t.agent_mask)):
            if role in paired.missing:
                self._problem(self._some_lack(role))
                continue
            arr = paired.depth if role == 'depth' else paired.mask
            if arr is None:
                continue
            if role == 'depth' and paired.info is None:
                self._problem(f'no camera_info on {t.camera_info} came before some frames with depth; depth '
                              'is dropped for those frames')
                continue
            try:
                images.check_same_size(arr, rgb, role, topic, t.color)
            except InputError as err:
                self._problem(f'{err}; {role} is dropped for those frames')
                continue
            self._paired[role] += 1
            if rectify:
                arr = model.rectify(arr, nearest=True)
            if role == 'depth':
                frame.depth = arr
            else:
                frame.agent_mask = arr
        self.frame_count += 1
        return frame


class _StreamConn:
    def __init__(self, cid: int, topic: str, msgtype: str) -> None:
        self.id, self.topic, self.msgtype = cid, topic, msgtype


class StreamingMcap:
    """Reads an MCAP file front to back without its summary (for files cut short).

    Offers the part of rosbags' reader interface that :class:`BagFrameReader` uses:
    ``connections``, ``messages(connections)``, ``deserialize`` and ``close``. A file that ends
    mid-record raises at that point, after every complete message before it.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._ts = typestore()
        self.connections = self._scan()

    def _records(self) -> Iterator[Any]:
        from mcap.stream_reader import StreamReader

        with self.path.open('rb') as fh:
            yield from StreamReader(fh, skip_magic=False).records

    def _scan(self) -> list[_StreamConn]:
        from mcap.records import Channel, Schema

        schemas: dict[int, str] = {}
        conns: list[_StreamConn] = []
        try:
            for rec in self._records():
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    conns.append(_StreamConn(rec.id, rec.topic, schemas.get(rec.schema_id, '')))
        except Exception:  # the truncation point; what was scanned stands
            pass
        return conns

    def messages(self, connections: Sequence[Any] = ()) -> Iterator[tuple[Any, int, bytes]]:
        from mcap.records import Message

        by_id = {c.id: c for c in (connections or self.connections)}
        for rec in self._records():
            if isinstance(rec, Message) and rec.channel_id in by_id:
                yield by_id[rec.channel_id], rec.log_time, rec.data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._ts.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        pass


def read_frames(path: str | Path, topics: CameraTopics = CameraTopics(), **kwargs: Any) -> list[Frame]:
    """All frames of a bag as a list (see :class:`BagFrameReader`)."""
    with BagFrameReader(path, topics, **kwargs) as reader:
        return list(reader.frames())


def read_scalars(path: str | Path, topic: str) -> list[tuple[int, float]]:
    """``(log time ns, value)`` of a std_msgs Float32/Float64/Bool topic; [] when absent.

    To read scalars beside the images, pass ``scalar_topics`` to :class:`BagFrameReader` instead.
    """
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([Path(path)], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:  # (rosbags reads every topic for an empty list)
                return []
            return [(int(log_ns), float(reader.deserialize(raw, conn.msgtype).data))
                    for conn, log_ns, raw in reader.messages(connections=conns)]
    except Exception as err:
        msg = f'bag {path}: cannot read {topic} ({type(err).__name__}: {err})'
        raise BagError(msg) from err


def read_arrays(path: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """``(log times ns (n,), values (n, d) float32)`` of a std_msgs Float32MultiArray topic of fixed length ``d``
    (the sim recorder's ``/sim/action`` and ``/sim/observation``); empty arrays when the bag lacks the topic."""
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([Path(path)], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            rows = [(int(log_ns), np.asarray(reader.deserialize(raw, conn.msgtype).data, np.float32))
                    for conn, log_ns, raw in reader.messages(connections=conns)] if conns else []
    except Exception as err:
        msg = f'bag {path}: cannot read {topic} ({type(err).__name__}: {err})'
        raise BagError(msg) from err
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
    sizes = {len(v) for _, v in rows}
    if len(sizes) != 1:
        msg = f'bag {path}: {topic} has arrays of different lengths ({sorted(sizes)}); it is not one signal'
        raise BagError(msg)
    return np.array([t for t, _ in rows], np.int64), np.stack([v for _, v in rows])


# -- writing -------------------------------------------------------------------------------------

def make_image_msg(ts: Any, arr: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Any:
    """A rosbags sensor_msgs/msg/Image holding ``arr`` (see :func:`images.image_fields`)."""
    f = images.image_fields(arr, encoding)
    return ts.types[IMAGE_TYPE](header=make_header(ts, stamp_ns, frame_id), height=f['height'],
                                width=f['width'], encoding=f['encoding'], is_bigendian=f['is_bigendian'],
                                step=f['step'], data=np.frombuffer(f['data'], dtype=np.uint8))


def make_header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    Time = ts.types['builtin_interfaces/msg/Time']
    Header = ts.types['std_msgs/msg/Header']
    return Header(stamp=Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
                  frame_id=frame_id)


def open_writer(path: str | Path, *, compress: bool = True) -> Any:
    """A rosbags rosbag2 writer (MCAP storage, zstd chunk compression)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    path = Path(path)
    if path.exists():
        msg = f'{path} exists already; remove it or choose another output'
        raise BagError(msg)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    return writer


def write_reward_bag(
    source: str | Path,
    dest: str | Path,
    rewards: Sequence[tuple[int, float]],
    episode_return: float,
    *,
    copy: bool = True,
    reward_topic: str = '/p2r/reward',
    return_topic: str = '/p2r/episode_return',
) -> Path:
    """Write ``dest``: a copy of ``source`` plus reward topics (``copy``), or a sidecar bag with them only.

    Args:
        rewards: ``(stamp_ns, reward)`` per scored frame; written at that log time.
        episode_return: written once on ``return_topic`` at the last reward's time.
    """
    from rosbags.highlevel import AnyReader

    ts = typestore()
    Float32 = ts.types['std_msgs/msg/Float32']
    dest = Path(dest)
    writer = open_writer(dest)
    with writer:
        if copy:
            try:
                with AnyReader([Path(source)], default_typestore=ts) as reader:
                    conn_map = {}
                    for c in reader.connections:
                        conn_map[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data,
                                                               rihs01=c.digest, typestore=ts)
                    for c, log_ns, raw in reader.messages():
                        writer.write(conn_map[c.id], log_ns, raw)
            except BagError:
                raise
            except Exception as err:
                msg = f'bag {source} could not be copied ({type(err).__name__}: {err})'
                raise BagError(msg) from err
        rc = writer.add_connection(reward_topic, 'std_msgs/msg/Float32', typestore=ts)
        ec = writer.add_connection(return_topic, 'std_msgs/msg/Float32', typestore=ts)
        last = 0
        for stamp, r in rewards:
            writer.write(rc, int(stamp), ts.serialize_cdr(Float32(data=float(r)), 'std_msgs/msg/Float32'))
            last = max(last, int(stamp))
        writer.write(ec, last, ts.serialize_cdr(Float32(data=float(episode_return)), 'std_msgs/msg/Float32'))
    return dest

