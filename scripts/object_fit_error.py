"""How far the rigid selection's object tracks are from the truth, frame by frame, on recorded demos.

    python scripts/object_fit_error.py .cache/bench/tierA/drawer-open-v3/demo_0[012]

For each demo bag (recorded by ``p2r-sim`` with ground truth): the points the rigid search finds on its
objects (the draw that finds the most, before the backward check), and at eleven frames spread over the demo
the median distance of their tracks from the true ones (px at 256x256), the share of them that the truth shows visible, and their true displacement from the first
frame. A diagnostic of where an object's fitted motion leaves the object (docs/benchmark_findings.md).
"""

from __future__ import annotations

import sys

import numpy as np

from p2r_ros.bench.points import _load
from p2r_ros.config import scorer_config
from p2r_ros.core.demo import _find_objects, _object_tracks


def main(paths: list[str]) -> int:
    config = scorer_config()
    for path in paths:
        frames, truth = _load(path)
        tracked = _object_tracks(frames, config)
        seeds = tracked.seeds
        # The draw of the search that finds the most object points (before the backward check).
        objects = max((_find_objects(frames, tracked, config, d)[0] for d in range(config.rigid_draws)),
                      key=lambda o: int((o.group >= 0).sum()))
        kept = objects.group >= 0
        print(f'{path}: {int(kept.sum())} points on {len(set(objects.group[kept]))} object(s)')
        if not kept.any():
            continue
        true = truth.tracks(seeds[kept])
        scale = 256 / frames[0].size[1]
        err = np.nanmedian(np.linalg.norm(objects.tracks_2d[:, kept] - true.tracks, axis=2), axis=1) * scale
        shown = true.visible.mean(axis=1)
        moved = np.linalg.norm(true.tracks - true.tracks[0:1], axis=2).mean(axis=1) * scale
        at = np.linspace(0, len(frames) - 1, 11).astype(int)
        print('  frame             ' + ' '.join(f'{i:5d}' for i in at))
        print('  error (px)        ' + ' '.join(f'{err[i]:5.1f}' for i in at))
        print('  visible (share)   ' + ' '.join(f'{shown[i]:5.2f}' for i in at))
        print('  displacement (px) ' + ' '.join(f'{moved[i]:5.1f}' for i in at))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
