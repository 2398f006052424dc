"""``p2r-demo prepare DEMO -o demo.npz``: track, filter and lift a demo once, so the node starts fast.

DEMO is a rosbag2 bag (MCAP or SQLite; topic names as flags) or a video file (mp4/avi, RGB only).
Writes the prepared demo and a preview PNG beside it (first and last frames with the kept points
and their tracks).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from p2r_ros.cli.common import ArgumentParser, add_config_flags, add_topic_flags, cli_errors, configs_from, topics_from
from p2r_ros.core.demo import prepare_demo, save_demo
from p2r_ros.core.types import DemoTracks
from p2r_ros.io.bag import is_bag, source_hash
from p2r_ros.io.demo_source import read_demo_frames


def draw_preview(demo: DemoTracks, first: np.ndarray, last: np.ndarray, scale: int = 4) -> np.ndarray:
    """``(h*scale, 2*w*scale, 3) uint8`` RGB: first and last frames with kept points and tracks."""
    def up(img: np.ndarray) -> np.ndarray:
        return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST).copy()

    a, b = up(first), up(last)
    tracks = demo.tracks_2d * scale
    n = demo.num_points
    for i in range(n):
        hue = int(180 * i / max(1, n))
        color = cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2RGB)[0, 0].tolist()
        pts = np.round(tracks[:, i]).astype(np.int32)
        cv2.circle(a, tuple(int(x) for x in pts[0]), 3, color, -1)
        cv2.polylines(b, [pts.reshape(-1, 1, 2)], False, color, 1)
        cv2.circle(b, tuple(int(x) for x in pts[-1]), 3, color, -1)
    return np.hstack([a, b])


@cli_errors('p2r-demo')
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog='p2r-demo', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='cmd', required=True)
    prep = sub.add_parser('prepare', help='prepare a demo')
    prep.add_argument('demo', help='rosbag2 bag directory, .mcap file or video file')
    prep.add_argument('-o', '--output', required=True, help='prepared demo to write (.npz)')
    prep.add_argument('--no-preview', action='store_true', help='do not write the preview PNG')
    add_topic_flags(prep)
    add_config_flags(prep)
    args = parser.parse_args(argv)
    cfg, ncfg = configs_from(args)
    frames, problems = read_demo_frames(args.demo, topics_from(args), tolerance_s=ncfg.sync_tolerance_s)
    for p in problems:
        print(f'p2r-demo: warning: {p}', file=sys.stderr)
    source = {'path': str(Path(args.demo).resolve()), 'sha256': source_hash(args.demo), 'problems': problems,
              'kind': 'bag' if is_bag(args.demo) else 'video'}
    demo = prepare_demo(frames, cfg, source=source)
    out = save_demo(demo, args.output)
    print(json.dumps({'output': str(out), 'points': demo.num_points, 'frames': demo.length,
                      'dims': demo.metadata['dims'], 'counts': demo.metadata['counts']}))
    if not args.no_preview:
        preview = out.with_suffix('.png')
        cv2.imwrite(str(preview), draw_preview(demo, frames[0].rgb, frames[-1].rgb)[..., ::-1])
        print(f'preview: {preview}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
