"""The rollout's cost per frame at 640x480 with ``object_tracker`` none (the tracker alone) and icp (its fit
compiled, as a scorer with it runs, and as numpy statements; and compiled with its model kept near its points and
growing, ``object_model_margin: 0.25`` and ``object_model_growth``), in one run.

The latency bench's drawer-open demo and rollout (recorded once into ``.cache/bench/latency`` by
:func:`p2r_ros.bench.latency.ensure_frames`); the demo is prepared with the defaults, so that its objects (the rigid
selection's groups) are the same for both. Each way is run three times, alternating, and every run is printed::

    python scripts/objtrack_speed.py
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from p2r_ros.bench.latency import ensure_frames
from p2r_ros.config import scorer_config
from p2r_ros.core import EpisodeScorer, kernels
from p2r_ros.io.bag import read_frames
from p2r_ros.io.demo_source import load_demo

FIT = ('surface_at', 'icp_fit')  # the object tracker's kernels


def main() -> None:
    kernels.use_compiled()
    demo_bag, rollout_bag = ensure_frames(Path('.cache/bench/latency'))
    demo = load_demo(demo_bag, scorer_config())
    frames = read_frames(rollout_bag)
    groups = 0 if demo.groups is None else len(np.unique(demo.groups[demo.groups >= 0]))
    print(f'demo: {demo.num_points} points on {groups} objects; rollout: {len(frames)} frames of '
          f'{frames[0].size[1]}x{frames[0].size[0]}')
    compiled = {name: getattr(kernels, name) for name in FIT}
    for run in range(1, 4):
        medians = {}
        for way in ('none', 'icp', 'icp, numpy fit', 'icp, growing'):
            name = way.split(',')[0]
            for fn in FIT:
                setattr(kernels, fn, getattr(kernels.numpy_kernels, fn) if 'numpy' in way else compiled[fn])
            grow = {'object_model_margin': 0.25, 'object_model_growth': True} if 'growing' in way else {}
            scorer = EpisodeScorer(demo, scorer_config(object_tracker=name, **grow))
            t0 = time.perf_counter()
            scorer.start(frames[0])
            start = time.perf_counter() - t0
            steps = []
            for f in frames[1:]:
                t0 = time.perf_counter()
                scorer.step(f)
                steps.append(time.perf_counter() - t0)
            scorer.abort()
            medians[way] = 1000 * np.median(steps)
            print(f'run {run}, object_tracker {way}: start {1000 * start:.1f} ms, step median {medians[way]:.2f} ms, '
                  f'p99 {1000 * np.percentile(steps, 99):.2f} ms')
        print(f'run {run}, step medians: icp / none {medians["icp"] / medians["none"]:.1f}x, numpy fit / compiled '
              f'{medians["icp, numpy fit"] / medians["icp"]:.1f}x, growing / icp '
              f'{medians["icp, growing"] / medians["icp"]:.2f}x')


if __name__ == '__main__':
    main()
