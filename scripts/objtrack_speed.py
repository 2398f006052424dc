"""The rollout's cost per frame at 640x480 with ``object_tracker`` none (the tracker alone) and icp, in one run.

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


def main() -> None:
    kernels.use_compiled()
    demo_bag, rollout_bag = ensure_frames(Path('.cache/bench/latency'))
    demo = load_demo(demo_bag, scorer_config())
    frames = read_frames(rollout_bag)
    groups = 0 if demo.groups is None else len(np.unique(demo.groups[demo.groups >= 0]))
    print(f'demo: {demo.num_points} points on {groups} objects; rollout: {len(frames)} frames of '
          f'{frames[0].size[1]}x{frames[0].size[0]}')
    for run in range(1, 4):
        medians = {}
        for name in ('none', 'icp'):
            scorer = EpisodeScorer(demo, scorer_config(object_tracker=name))
            t0 = time.perf_counter()
            scorer.start(frames[0])
            start = time.perf_counter() - t0
            steps = []
            for f in frames[1:]:
                t0 = time.perf_counter()
                scorer.step(f)
                steps.append(time.perf_counter() - t0)
            scorer.abort()
            medians[name] = 1000 * np.median(steps)
            print(f'run {run}, object_tracker {name}: start {1000 * start:.1f} ms, step median {medians[name]:.2f} ms, '
                  f'p99 {1000 * np.percentile(steps, 99):.2f} ms')
        print(f'run {run}, icp / none, step median: {medians["icp"] / medians["none"]:.0f}x')


if __name__ == '__main__':
    main()
