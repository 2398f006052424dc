"""How much of each object model lies on the object: the share of an ObjectTracker model's first-frame pixels that
the simulator puts on a moved body, for the first demo of each task, at several model radii
(``object_model_radius``; docs/benchmark_findings.md, "Objects tracked as wholes in the depth").

The demo is prepared as ``p2r-bench points --set object_tracker=icp --set departure_check=true`` prepares it; its
kept points' groups are the objects::

    python scripts/object_model_purity.py A 1.0 0.5 0.25    # tier, then the radii (seed-grid steps)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from p2r_ros.bench.points import _load, model_purity
from p2r_ros.config import scorer_config
from p2r_ros.core import kernels
from p2r_ros.core.demo import prepare_demo
from p2r_ros.core.objtrack import ObjectTracker, object_tracker
from p2r_ros.core.track import make_tracker


def main() -> None:
    tier, radii = sys.argv[1], [float(r) for r in sys.argv[2:]] or [1.0, 0.5]
    kernels.use_compiled()
    root = Path(f'.cache/bench/tier{tier}')
    shares: dict[float, list[float]] = {r: [] for r in radii}
    for task in sorted(p for p in root.iterdir() if (p / 'demo_00').exists()):
        frames, truth = _load(task / 'demo_00')
        demo = prepare_demo(frames, scorer_config(object_tracker='icp', departure_check=True))
        moved = np.isin(truth.segmentation[0].astype(int) - 1, truth.moved_bodies)
        cells = []
        for r in radii:
            cfg = scorer_config(object_tracker='icp', departure_check=True, object_model_radius=r)
            tracker = object_tracker(make_tracker(cfg), demo.groups, frames[0].size[1], cfg,
                                     use_agent_mask=bool(cfg.use_agent_mask))
            if not isinstance(tracker, ObjectTracker):  # no groups
                cells.append('no objects')
                continue
            tracker.start(frames[0], demo.tracks_2d[0])
            parts = []
            for g, share in model_purity(tracker.models, frames[0].K, moved).items():
                shares[r].append(share)
                parts.append(f'{share:.2f} of {len(tracker.models[g])}')
            cells.append(', '.join(parts) or 'no objects')
        print(f'{task.name}: ' + ' | '.join(f'radius {r}: {c}' for r, c in zip(radii, cells)), flush=True)
    print('mean over the objects: ' + ', '.join(f'radius {r}: {np.mean(v):.2f}' for r, v in shares.items() if v))


if __name__ == '__main__':
    main()
