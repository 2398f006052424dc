"""A camera for the node's fault test: a bag's colour frames published in a loop at ``--rate`` Hz, stamped
with the wall clock, until the process is stopped (the test kills it, pauses it, starts another)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument('bag')
    parser.add_argument('--rate', type=float, default=20.0)
    parser.add_argument('--topic', default='/camera/color/image_raw')
    args = parser.parse_args()
    import rclpy
    from rosmsgs import image
    from sensor_msgs.msg import Image

    from p2r_ros.io.bag import read_frames

    frames = read_frames(args.bag)
    rclpy.init()
    node = rclpy.create_node('fault_test_camera')
    pub = node.create_publisher(Image, args.topic, 10)
    msgs = [image(f.rgb, 'rgb8', 0, f.camera_frame) for f in frames]
    t0, i = time.monotonic(), 0
    while True:
        msg = msgs[i % len(msgs)]
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        pub.publish(msg)
        i += 1
        time.sleep(max(0.0, t0 + i / args.rate - time.monotonic()))


if __name__ == '__main__':
    main()
