"""The demo's seed regions against the truth: for each demo, how many first-frame pixels the depth shows leaving
(``p2r_ros.core.demo.departed_region``) and the scene's changes mark (``changed_region``), and the share of each
on the bodies the episode moved (its precision) and of those bodies' pixels it covers (docs/benchmark_findings.md,
"Seeds where the depth shows a surface leaving").

    python scripts/departed_pixels.py .cache/bench/tierA .cache/bench/tierD     # every task's first 3 demos
    python scripts/departed_pixels.py bags --demos 1
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from p2r_ros.bench.points import _load
from p2r_ros.config import scorer_config
from p2r_ros.core.demo import changed_region, departed_region


def demo_row(path: Path, cfg) -> dict[str, float]:
    frames, truth = _load(path)
    moved = sorted(set(truth.moved_bodies) - set(truth.agent_bodies))
    on = np.isin(truth.segmentation[0].astype(int) - 1, moved)
    row: dict[str, float] = {'moved_px': int(on.sum())}
    for name, region in (('departed', departed_region(frames, cfg)), ('changed', changed_region(frames, cfg))):
        row[f'{name}_px'] = int(region.sum())
        row[f'{name}_precision'] = float((region & on).sum() / region.sum()) if region.any() else float('nan')
        row[f'{name}_coverage'] = float((region & on).sum() / on.sum()) if on.any() else float('nan')
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('datasets', nargs='+', help='folders of task folders of demo_NN bags (a tier, or bags/)')
    ap.add_argument('--demos', type=int, default=3, help='the first N demos of each task')
    args = ap.parse_args()
    cfg = scorer_config()
    print('| dataset / task | demos | moved px | departed px / precision / coverage | changed px / precision / coverage |')
    print('|---|---|---|---|---|')
    for data in args.datasets:
        rows_all = []
        tasks = sorted(p.parent.parent for p in Path(data).glob('**/demo_00/metadata.yaml'))
        for task in tasks:
            demos = sorted(task.glob('demo_*'))[:args.demos]
            rows = [demo_row(d, cfg) for d in demos]
            rows_all += rows

            def m(k, rows=rows):
                return float(np.nanmean([r[k] for r in rows]))

            print(f'| {task.relative_to(data)} | {len(rows)} | {m("moved_px"):.0f} | {m("departed_px"):.0f} / '
                  f'{m("departed_precision"):.2f} / {m("departed_coverage"):.2f} | {m("changed_px"):.0f} / '
                  f'{m("changed_precision"):.2f} / {m("changed_coverage"):.2f} |')
        worst = min(r['departed_precision'] for r in rows_all if np.isfinite(r['departed_precision']))
        print(f'| {data}: mean of {len(rows_all)} demos (worst departed precision {worst:.2f}) | | | '
              f'{np.nanmean([r["departed_precision"] for r in rows_all]):.2f} / '
              f'{np.nanmean([r["departed_coverage"] for r in rows_all]):.2f} | '
              f'{np.nanmean([r["changed_precision"] for r in rows_all]):.2f} / '
              f'{np.nanmean([r["changed_coverage"] for r in rows_all]):.2f} |')


if __name__ == '__main__':
    main()
