"""Demo by demo, where the kept points end against the truth, with the point tracker alone and with the object
tracker (docs/benchmark_findings.md, "Objects tracked as wholes in the depth"). For each demo: the kept points, how
many lie on a moved body, the true motion of those, and their median error (px) in the last frame (the goal the
reward aims at) and along the way, every 8 frames, with the share of them that the camera sees (the truth)::

    python scripts/objtrack_demo_goals.py A drawer-open-v3 [--set name=value ...]   # tier, task, then overrides
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from p2r_ros.bench.points import _load
from p2r_ros.config import scorer_config
from p2r_ros.core import kernels
from p2r_ros.core.demo import prepare_demo


def main() -> None:
    tier, task = sys.argv[1], sys.argv[2]
    sets = [a for a in sys.argv[3:] if a != '--set']
    overrides = {k: v for k, v in (a.split('=', 1) for a in sets)}
    kernels.use_compiled()
    root = Path(f'.cache/bench/tier{tier}') / task
    for demo_dir in sorted(root.glob('demo_*')):
        frames, truth = _load(demo_dir)
        for name in ('none', 'icp'):
            demo = prepare_demo(frames, scorer_config({**overrides, 'object_tracker': name}))
            tracks = demo.tracks_2d
            true = truth.tracks(tracks[0])
            on = np.isin(truth.body_at(tracks[0]), truth.moved_bodies)
            if not on.any():
                print(f'{demo_dir.name}, object_tracker {name}: {tracks.shape[1]} points, none on a moved body')
                continue
            err = np.linalg.norm(tracks[:, on] - true.tracks[:, on], axis=2)
            moved = np.linalg.norm(true.tracks[-1, on] - true.tracks[0, on], axis=1)
            path = ' '.join(f'{np.median(err[i]):.0f} ({true.visible[i, on].mean():.2f})'
                            for i in range(0, len(frames), 8))
            print(f'{demo_dir.name}, object_tracker {name}: {tracks.shape[1]} points, {on.sum()} on moved bodies, '
                  f'true motion {np.median(moved):.1f} px, goal error {np.median(err[-1]):.1f} px; every 8 frames: '
                  f'{path}', flush=True)


if __name__ == '__main__':
    main()
