"""The rollouts' first-frame matches of each demo's object points, against the truth, with ``object_placement`` off
and on (docs/benchmark_findings.md, "Each demo object found again at the start"). For every demo whose selection
keeps an object: the median error (px, the rollout's own) of its object points that lie on a moved body and are
in view, per rollout; printed as the median over the rollouts, the share of rollouts under 2 px, how many got
worse by more than a pixel, and the start's median time::

    python scripts/placement_matches.py A [--rollouts 20] [--tasks drawer-open-v3 ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from p2r_ros.bench.points import _load
from p2r_ros.config import scorer_config
from p2r_ros.core import kernels
from p2r_ros.core.demo import demo_from_selection, demo_uses_3d, select_seeds
from p2r_ros.core.episode import EpisodeScorer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('tier')
    parser.add_argument('--rollouts', type=int, default=20)
    parser.add_argument('--tasks', nargs='*', default=None)
    args = parser.parse_args()
    kernels.use_compiled()
    configs = [scorer_config({'object_placement': on}) for on in (False, True)]
    tier = Path(f'.cache/bench/tier{args.tier}')
    tasks = args.tasks or sorted(p.name for p in tier.iterdir() if p.is_dir())
    errors: list[list[float]] = [[], []]
    for task in tasks:
        for demo_dir in sorted((tier / task).glob('demo_*')):
            frames, truth = _load(demo_dir)
            sel = select_seeds(frames, configs[0])
            demo = demo_from_selection(frames, sel, configs[0], use_3d=demo_uses_3d(frames, configs[0]))
            if demo.groups is None:
                continue
            on = np.isin(truth.body_at(demo.tracks_2d[0]), truth.moved_bodies) & (demo.groups >= 0)
            scorers = [EpisodeScorer(demo, cfg) for cfg in configs]
            err, ms = [[], []], [[], []]
            for rollout in sorted((tier / task).glob('rollout_*'))[:args.rollouts]:
                rframes, rtruth = _load(rollout)
                uv, vis, _ = truth.counterpart(rtruth, demo.tracks_2d[0])
                seen = vis & on
                for i, scorer in enumerate(scorers):
                    t0 = time.perf_counter()
                    start = scorer.start(rframes[0])
                    ms[i].append(1000 * (time.perf_counter() - t0))
                    scorer.abort()
                    err[i].append(float(np.median(np.linalg.norm(start.matched_points[seen] - uv[seen], axis=1))))
            off, placed = np.array(err[0]), np.array(err[1])
            print(f'{task} {demo_dir.name}: median {np.median(off):.2f} -> {np.median(placed):.2f} px, under 2 px '
                  f'{np.mean(off < 2):.2f} -> {np.mean(placed < 2):.2f}, worse by more than 1 px in '
                  f'{int(np.sum(placed > off + 1))} of {len(off)}; start {np.median(ms[0]):.0f} -> '
                  f'{np.median(ms[1]):.0f} ms', flush=True)
            errors[0] += err[0]
            errors[1] += err[1]
    off, placed = np.array(errors[0]), np.array(errors[1])
    if len(off):
        print(f'tier {args.tier}, {len(off)} rollouts x demos: median {np.median(off):.2f} -> {np.median(placed):.2f} '
              f'px, under 2 px {np.mean(off < 2):.2f} -> {np.mean(placed < 2):.2f}, worse by more than 1 px in '
              f'{int(np.sum(placed > off + 1))}')


if __name__ == '__main__':
    main()
