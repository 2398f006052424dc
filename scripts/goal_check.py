"""Where a demo's kept object points end, by the rigid selection's motion and by the object tracker, against the truth.

    python scripts/goal_check.py .cache/bench/tierA/door-open-v3/demo_01 --set rigid_draws=4 --set object_goal_check=true

For each demo bag (recorded by ``p2r-sim`` with ground truth): the rigid selection's kept points, and the median
distance (px) of their last-frame positions (the goal) and of all their positions from the true ones: by the
selection's motion; by the object tracker (where ``object_tracker`` is ``icp``) without ``object_goal_check``; and as
the demo is prepared, where the motion's tracks stay for an object whose fit was held still, or (with
``object_goal_check``) lost its goal (docs/benchmark_findings.md).
"""

from __future__ import annotations

import argparse
import copy
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from p2r_ros.bench.points import _load
from p2r_ros.cli.common import parse_overrides
from p2r_ros.config import scorer_config
from p2r_ros.core.demo import _objects_tracked, _rigid_selection


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('demos', nargs='+')
    ap.add_argument('--set', action='append', default=[], metavar='NAME=VALUE', help='a scorer parameter')
    args = ap.parse_args(argv)
    config = scorer_config(parse_overrides(args.set))
    for path in args.demos:
        frames, truth = _load(Path(path))
        sel = _rigid_selection(frames, config)
        idx = np.flatnonzero(sel.keep)
        if not len(idx):
            print(f'{path}: no rigid object kept')
            continue
        true = truth.tracks(sel.seeds[idx]).tracks

        def error(tracks: np.ndarray) -> tuple[float, float]:
            e = np.linalg.norm(tracks[:, idx] - true, axis=2)
            return float(np.nanmedian(e[-1])), float(np.nanmedian(e))

        fitted = _objects_tracked(frames, copy.deepcopy(sel), replace(config, object_goal_check=False))
        prepared = _objects_tracked(frames, copy.deepcopy(sel), config)
        c = prepared.counts
        rows = [('the motion', sel.tracks), ('the object tracker', fitted.tracks), ('prepared', prepared.tracks)]
        print(f'{path}: {len(idx)} points, {sel.counts["rigid_draws"]} draw(s); goal / all frames (px): '
              + ', '.join('{} {:.1f} / {:.1f}'.format(name, *error(t)) for name, t in rows)
              + f' (held still {c.get("object_tracker_held_still", 0)}, of them goal lost '
              f'{c.get("object_tracker_lost_goal", 0)})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
