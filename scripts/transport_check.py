"""How much a real camera's recording changes the rewards: each bundled task's demo and rollouts transcoded as a
RealSense-like driver records them (jpeg colour, compressedDepth 16UC1 depth, RealSense topic names), and with a
known lens distortion (plumb_bob), then rescored like the raw bags.

    python scripts/transport_check.py [--tasks drawer-open-v3 ...] [--out .cache/transport]

Prints, per task and variant, each rollout's return beside the raw one, the largest relative difference, and whether
every success still ranks above every failure. docs/transports.md shows its output.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from p2r_ros.cli.rescore import main as rescore
from p2r_ros.config import scorer_config
from p2r_ros.core.demo import save_demo
from p2r_ros.io.demo_source import load_demo
from p2r_ros.io.bag import bag_custom_data
from p2r_ros.io.transcode import transcode_bag
from p2r_ros.io.presets import CAMERA_PRESETS

BAGS = Path(__file__).resolve().parents[1] / 'bags'
LENS = ('plumb_bob', [-0.15, 0.05, 0.0005, -0.0005, 0.0])


def variants() -> dict[str, dict]:
    """How the rollouts (and, with ``demo_too``, the demo) are recorded, and the flags they are scored with."""
    rs = {'out_topics': CAMERA_PRESETS['realsense'].topics, 'compress': True}
    lens = {'compress': False, 'distortion': LENS}
    return {
        'raw': {},
        'realsense layout (jpeg 90, compressedDepth)': {'transcode': rs, 'flags': ['--camera', 'realsense']},
        'the same, the demo recorded so too': {'transcode': rs, 'flags': ['--camera', 'realsense'], 'demo_too': True},
        'a lens (plumb_bob), undistorted': {'transcode': lens},
        'a lens (plumb_bob), distortion ignored': {'transcode': lens, 'flags': ['--set', 'undistort=false']},
    }


def returns(out: Path) -> dict[str, float]:
    with (out / 'summary.csv').open() as fh:
        return {row['episode']: float(row['return']) for row in csv.DictReader(fh)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--tasks', nargs='+', default=['drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3'])
    p.add_argument('--out', default='.cache/transport')
    args = p.parse_args()
    root = Path(args.out)
    shutil.rmtree(root, ignore_errors=True)
    table = []
    for task in args.tasks:
        src = sorted((BAGS / task).glob('*_0*'))
        success = {b.name: json.loads(bag_custom_data(b)['p2r_sim']).get('success') for b in src}
        base = None
        raw_demo = root / task / 'demo.npz'
        save_demo(load_demo(src[0], scorer_config(point_dims='auto')), raw_demo)
        for name, v in variants().items():
            d = root / task / ''.join(c if c.isalnum() else '_' for c in name)
            if 'transcode' in v:
                bags = [transcode_bag(b, d / 'bags' / b.name, **v['transcode']) for b in src]
            else:
                bags = src
            # The demo is the raw one, prepared once, unless the variant records it too.
            demo, rollouts = (bags[0] if v.get('demo_too') else raw_demo), bags[1:]
            flags = list(v.get('flags', []))
            rc = rescore(['--demo', str(demo), '--out', str(d / 'out'), *map(str, rollouts), '--no-plots',
                          '--set', 'point_dims=auto', *flags])
            if rc != 0:
                print(f'{task} {name}: p2r-rescore exited {rc}', file=sys.stderr)
                return rc
            r = returns(d / 'out')
            base = base or r
            rel = max(abs(r[k] - base[k]) / abs(base[k]) for k in base)
            good = [r[k] for k in r if success[k]]
            bad = [r[k] for k in r if not success[k]]
            ranked = min(good) > max(bad) if good and bad else None
            table.append((task, name, ' '.join(f'{r[k]:.4f}' for k in sorted(r)), rel, ranked))
    print('| task | variant | returns (rollout_000..003) | largest difference from raw | successes above failures |')
    print('|---|---|---|---|---|')
    for task, name, rets, rel, ranked in table:
        print(f'| {task} | {name} | {rets} | {100 * rel:.1f} % | {"yes" if ranked else "no"} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
