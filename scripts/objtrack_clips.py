"""TAP-Vid figures of the trackers on the oracle's points of held-out clips: the points on the bodies each scene
moves, tracked by Lucas-Kanade alone and by the object tracker over it (each true body one object, fitted in the
clip's depth), as ``p2r-bench points`` tracks the oracle's seeds (docs/benchmark_findings.md, "The tracker
against the truth").

    p2r-sim trackdata --out .cache/train/tracks_val --scenes 60 --episodes 12 --seed 1   # unseen seeds
    python scripts/objtrack_clips.py                   # every clip there; or the first N: objtrack_clips.py N
    python scripts/objtrack_clips.py 84 --set object_model_radius=0.5
"""

from __future__ import annotations

import argparse
import json

from p2r_ros.bench.points import oracle_tracker
from p2r_ros.cli.common import parse_overrides
from p2r_ros.config import scorer_config
from p2r_ros.core.track import make_tracker
from p2r_ros.sim.trackdata import index_clips
from p2r_ros.train.tracker import evaluate_clips


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('n', nargs='?', type=int, default=None, help='the first N clips (sorted); default all')
    ap.add_argument('--clips', default='.cache/train/tracks_val', help='folder of clips (p2r-sim trackdata --out)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='a scorer parameter')
    args = ap.parse_args()
    paths = index_clips(args.clips)[:args.n]
    overrides = parse_overrides(args.set)
    lk, icp = scorer_config(overrides), scorer_config({**overrides, 'object_tracker': 'icp'})
    variants = {
        'lk': lambda *_: make_tracker(lk),
        'icp over lk': lambda bodies, size: oracle_tracker(make_tracker(icp), bodies, size[1], icp, masks=False),
    }
    print(json.dumps({name: {k: round(v, 3) for k, v in m.items()}
                      for name, m in evaluate_clips(variants, paths, on='moved').items()}, indent=1))


if __name__ == '__main__':
    main()
