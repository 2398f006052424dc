"""TAP-Vid figures of Lucas-Kanade and of the ptrack tracker's inference variants on held-out clips (docs/backends.md).

    python scripts/ptrack_variants.py 84    # the first N clips of .cache/train/tracks_val (p2r-sim trackdata --seed 1)
"""
import numpy as np, random, json, sys
from p2r_ros.backends.ptrack import load_weights, PtrackTracker, DEFAULT_WEIGHTS
from p2r_ros.sim.trackdata import index_clips, load_clip
from p2r_ros.core.track import track_sequence, make_tracker
from p2r_ros.config import scorer_config
from p2r_ros.core.types import Frame
from p2r_ros.bench.metrics import tapvid_metrics
net, h = load_weights(DEFAULT_WEIGHTS)
paths = index_clips('.cache/train/tracks_val')
random.Random(0).shuffle(paths)
variants = {'lk': lambda: make_tracker(scorer_config()),
            'ptrack (lk motion, template follows)': lambda: PtrackTracker(net, h),
            'ptrack (lk motion, query template only)': lambda: PtrackTracker(net, h, update_template=False),
            'ptrack (net motion, template follows)': lambda: PtrackTracker(net, h, motion='net'),
            'ptrack (net motion, query template only)': lambda: PtrackTracker(net, h, motion='net', update_template=False)}
out = {}
for name, mk in variants.items():
    rows = []
    for p in paths[:int(sys.argv[1])]:
        c = load_clip(p)
        frames = [Frame(rgb=np.ascontiguousarray(im), stamp_ns=i) for i, im in enumerate(c['rgb'])]
        pred, pv = track_sequence(mk(), frames, c['tracks'][0])
        rows.append(tapvid_metrics(pred, pv, c['tracks'], c['visible'], c['rgb'].shape[1:3]))
    out[name] = {k: round(float(np.mean([r[k] for r in rows])), 3) for k in ('delta_avg', 'occlusion_accuracy', 'average_jaccard')}
    print(name, out[name], flush=True)
