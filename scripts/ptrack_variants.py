"""TAP-Vid figures of Lucas-Kanade and of the ptrack tracker's inference variants on held-out clips
(docs/benchmark_findings.md, "The tracker against the truth").

    python scripts/ptrack_variants.py 84    # the first N clips (shuffled with seed 0) of .cache/train/tracks_val
                                            # (p2r-sim trackdata --out .cache/train/tracks_val ... --seed 1)
"""

from __future__ import annotations

import random
import sys

from p2r_ros.backends.ptrack import DEFAULT_WEIGHTS, PtrackTracker, load_weights
from p2r_ros.config import scorer_config
from p2r_ros.core.track import make_tracker
from p2r_ros.sim.trackdata import index_clips
from p2r_ros.train.tracker import evaluate_clips


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 84
    net, header = load_weights(DEFAULT_WEIGHTS)
    paths = index_clips('.cache/train/tracks_val')
    random.Random(0).shuffle(paths)
    lk = scorer_config({})
    variants = {
        'lk': lambda *_: make_tracker(lk),
        'ptrack (lk motion, template follows)': lambda *_: PtrackTracker(net, header, update_template=True),
        'ptrack (lk motion, query template only)': lambda *_: PtrackTracker(net, header),
        'ptrack (net motion, template follows)':
            lambda *_: PtrackTracker(net, header, motion='net', update_template=True),
        'ptrack (net motion, query template only)': lambda *_: PtrackTracker(net, header, motion='net'),
    }
    for name, m in evaluate_clips(variants, paths[:n]).items():
        print(name, {k: round(v, 3) for k, v in m.items()})


if __name__ == '__main__':
    main()
