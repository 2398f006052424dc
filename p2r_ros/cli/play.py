"""``p2r-play BAG``: publish a rosbag2 bag's topics as recorded, for machines without ``ros2 bag play``.

Messages are published in log-time order with their recorded header stamps, paced at the
recorded rate times ``--rate``. Messages are sent as the bag's serialized CDR bytes, so any
message type whose Python package is installed can be played.

    p2r-play bags/drawer-open-v3/rollout_000 --rate 0.5 --topics /camera/color/image_raw /camera/depth/image_raw
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any

from p2r_ros.cli.common import ArgumentParser, cli_errors
from p2r_ros.errors import BagError


def message_class(msgtype: str) -> Any:
    """``sensor_msgs/msg/Image`` -> the rclpy message class."""
    pkg, kind, name = msgtype.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError) as err:
        msg = f'message type {msgtype} is not installed (import {pkg}.{kind} failed); skip its topic with --topics'
        raise BagError(msg) from err


def has_message_class(msgtype: str) -> bool:
    """Whether the rclpy message class of ``msgtype`` can be imported."""
    try:
        message_class(msgtype)
    except BagError:
        return False
    return True


#: After the first subscriber is matched, how long to wait for the others before playing (s).
SETTLE_S = 0.5


@cli_errors('p2r-play')
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog='p2r-play', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('bag', help='rosbag2 bag directory or .mcap file')
    parser.add_argument('--rate', type=float, default=1.0, help='multiple of the recorded rate (default 1)')
    parser.add_argument('--topics', nargs='*', help='only these topics (default: all)')
    parser.add_argument('--map', action='append', default=[], metavar='FROM:=TO',
                        help='publish topic FROM under the name TO (repeatable)')
    parser.add_argument('--wait-subscribers', type=float, default=5.0, metavar='S',
                        help='wait up to S seconds for subscribers before playing: on every sensor_msgs topic outside /sim/, or '
                             f'{SETTLE_S:g} s past the first one matched (default 5)')
    parser.add_argument('--hold-first', type=float, default=0.0, metavar='S',
                        help='after the first frame (all messages of its stamp), pause S seconds')
    parser.add_argument('--start-delay', type=float, default=0.0, metavar='S',
                        help='wait S seconds after discovery before the first message')
    parser.add_argument('--camera-pose', default=None, metavar='TOPIC',
                        help="publish the colour camera's pose from the bag's /tf_static on TOPIC first, as a latched "
                             'geometry_msgs/TransformStamped (what reward_node reads on camera_pose)')
    args, ros_args = parser.parse_known_args(argv)
    if ros_args and ros_args[0] != '--ros-args':
        parser.error(f'unrecognized arguments: {" ".join(ros_args)} (ROS arguments go after --ros-args)')
    if args.rate <= 0:
        parser.error('--rate must be positive')
    mapping = {}
    for item in args.map:
        if ':=' not in item:
            parser.error(f'--map takes FROM:=TO, got {item!r}')
        a, b = item.split(':=', 1)
        mapping[a] = b
    path = Path(args.bag)
    from p2r_ros.io.bag import open_bag

    pose = _camera_pose(path) if args.camera_pose else None
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if not args.topics or c.topic in args.topics]
        if not args.topics:
            # Playing everything: a topic whose message type this install lacks is left out, with a word.
            for c in [c for c in conns if not has_message_class(c.msgtype)]:
                print(f'p2r-play: skipping {c.topic}: message type {c.msgtype} is not installed', file=sys.stderr)
                conns.remove(c)
        if not conns:
            raise BagError(f'bag {path} has none of the topics {args.topics}; it has '
                           f'{", ".join(sorted({c.topic for c in reader.connections}))}')
        count = _play(reader, conns, args, mapping, ros_args, pose)
    print(f'p2r-play: published {count} messages from {path}')
    return 0


def _camera_pose(path: Path) -> tuple[str, str, Any]:
    """``(parent, child, (4, 4))``: the colour camera's pose in the root of the bag's /tf_static tree."""
    from p2r_ros.io.bag import BagFrameReader

    with BagFrameReader(path, use_depth=False, use_agent_mask=False) as reader:
        next(reader.frames(), None)
        if reader.camera_pose is None:
            why = '; '.join(reader.problems) or 'it has no /tf_static'
            raise BagError(f'bag {path} gives no camera pose ({why}); play it without --camera-pose')
        return reader.pose_root, reader.pose_frame, reader.camera_pose


def _pose_message(parent: str, child: str, T: Any, stamp_ns: int) -> Any:
    from geometry_msgs.msg import TransformStamped
    from scipy.spatial.transform import Rotation

    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    t, q = msg.transform.translation, msg.transform.rotation
    t.x, t.y, t.z = (float(v) for v in T[:3, 3])
    q.x, q.y, q.z, q.w = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
    return msg


def _play(reader: Any, conns: list[Any], args: argparse.Namespace, mapping: dict[str, str], ros_args: list[str],
          pose: tuple[str, str, Any] | None = None) -> int:
    """Publish the messages of ``conns`` as recorded (after ``pose``, latched on ``--camera-pose``); returns how
    many."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    # Only the ROS arguments: rclpy would read sys.argv otherwise, and take --map FROM:=TO for a remap rule.
    rclpy.init(args=['p2r-play', *ros_args])
    node = rclpy.create_node('p2r_play')
    count = 0
    try:
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {c.id: node.create_publisher(message_class(c.msgtype), mapping.get(c.topic, c.topic), qos)
                for c in conns}
        if pose is not None:
            from geometry_msgs.msg import TransformStamped

            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            pose_pub = node.create_publisher(TransformStamped, args.camera_pose, latched)
            pose_pub.publish(_pose_message(*pose, time.time_ns()))
            count += 1
        # The simulator's ground truth (/sim/...) has no subscriber in a robot's graph: don't wait for one.
        image_pubs = [pubs[c.id] for c in conns if c.msgtype.startswith('sensor_msgs/msg/')
                      and not c.topic.startswith('/sim/')]
        if pose is not None:
            image_pubs.append(pose_pub)  # the pose reaches the node before the first frame
        # Wait until some subscriber is there (the colour one, usually), then a moment more for the others of the
        # same node to be matched; topics nobody subscribes (depth and mask for a 2-D node) are not waited for.
        deadline = time.monotonic() + args.wait_subscribers
        settled: float | None = None
        while time.monotonic() < deadline and not all(p.get_subscription_count() > 0 for p in image_pubs):
            if settled is None and any(p.get_subscription_count() > 0 for p in image_pubs):
                settled = time.monotonic() + SETTLE_S
            if settled is not None and time.monotonic() >= settled:
                break
            rclpy.spin_once(node, timeout_sec=0.05)
        time.sleep(args.start_delay)
        t_wall0 = time.monotonic()
        t_bag0 = first_stamp = None
        held = args.hold_first <= 0
        for conn, log_ns, raw in reader.messages(connections=conns):
            if t_bag0 is None:
                t_bag0 = first_stamp = log_ns
            if not held and log_ns > first_stamp:
                node.get_logger().info(f'holding after the first frame for {args.hold_first:.1f} s')
                time.sleep(args.hold_first)
                held = True
                t_wall0, t_bag0 = time.monotonic(), log_ns
            wait = t_wall0 + (log_ns - t_bag0) / 1e9 / args.rate - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[conn.id].publish(bytes(raw))
            count += 1
        time.sleep(0.2)  # let the last messages leave before the publishers go
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return count


if __name__ == '__main__':
    sys.exit(main())
