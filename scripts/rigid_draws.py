"""The rigid selection's verdict under several RANSAC draws, on recorded demos, against the truth.

    python scripts/rigid_draws.py .cache/bench/tierA --draws 6     # 18 demos, about 12 min on 2 cores

For each demo bag (recorded by ``p2r-sim`` with ground truth), the seeds are tracked once each way, then the
rigid search (:func:`p2r_ros.core.objects.find_objects`) is drawn ``--draws`` times with RANSAC seeds 0, 1, ...;
each draw is checked against the demo played backward with the same seed (as ``rigid_draws: 1`` does with seed 0).
A row per demo: for each draw, the kept points on the bodies the episode moved / the kept points (``0/0``: the draw
keeps nothing, and the selection would fall back on the motion selection). docs/benchmark_findings.md reads it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from pathlib import Path

import numpy as np


def _demo(args: tuple[str, int]) -> tuple[str, list[tuple[int, int]]]:
    from p2r_ros.bench.points import _load
    from p2r_ros.config import scorer_config
    from p2r_ros.core.demo import _backward_objects_mask, _find_objects, _object_tracks, _off_backward_objects

    path, draws = args
    frames, truth = _load(Path(path))
    config = scorer_config()
    forward, backward = _object_tracks(frames, config), None
    row = []
    for draw in range(draws):
        objects, _ = _find_objects(frames, forward, config, draw)
        keep = objects.group >= 0
        if keep.any():
            backward = backward or _object_tracks(frames[::-1], config)
            found = _backward_objects_mask(frames[::-1], backward, config, draw)
            idx = np.flatnonzero(keep)
            keep[idx] = ~_off_backward_objects((found,), objects.tracks_2d[-1, idx], objects.group[idx])
        kept = forward.seeds[keep]
        on = int(np.isin(truth.body_at(kept), truth.moved_bodies).sum()) if len(kept) else 0
        row.append((on, int(keep.sum())))
    return path, row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('datasets', nargs='+', help='tier folders (task/demo_NN bags inside) or demo bags')
    ap.add_argument('--draws', type=int, default=6)
    ap.add_argument('--demos', type=int, default=3, help='demos a task')
    ap.add_argument('--workers', type=int, default=2)
    args = ap.parse_args(argv)
    paths = []
    for d in map(Path, args.datasets):
        if (d / 'metadata.yaml').exists():
            paths.append(d)
        else:
            paths += [p for t in sorted(d.iterdir()) if t.is_dir() for p in sorted(t.glob('demo_*'))[:args.demos]]
    with mp.get_context('spawn').Pool(max(1, args.workers)) as pool:
        rows = dict(pool.imap(_demo, [(str(p), args.draws) for p in paths]))
    print('| demo | ' + ' | '.join(f'draw {d}' for d in range(args.draws)) + ' |')
    print('|---' * (args.draws + 1) + '|')
    for p in paths:
        print(f'| {p.parent.name}/{p.name} | ' + ' | '.join(f'{on}/{k}' for on, k in rows[str(p)]) + ' |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
