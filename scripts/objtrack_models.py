"""The object tracker on the oracle's seeds of one demo, with its model as built, kept near the hull of the
seeds (``object_model_margin``), and cut to the true body's pixels (an upper bound no pipeline has): the model's
purity (the share of its first-frame pixels on a moved body), TAP-Vid's figures and the goal error (px at 256),
and with ``--frames`` the fit frame by frame against the true motion (docs/benchmark_findings.md, "The model's
margin").

    python scripts/objtrack_models.py D door-open-v3 drawer-open-v3       # tier, tasks (their first demo)
    python scripts/objtrack_models.py D door-open-v3 --frames --margin 0.25
    python scripts/objtrack_models.py D door-open-v3 --frames --grow     # the model grows (object_model_growth)
    python scripts/objtrack_models.py bags drawer-open-v3 --grow           # the bundled bags' demos
    python scripts/objtrack_models.py A drawer-open-v3 --demo 2 --no-widen  # a small model not widened (object_model_widen)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from p2r_ros.bench.metrics import TAPVID_SIZE, tapvid_metrics
from p2r_ros.bench.points import _load, model_purity, oracle_tracker
from p2r_ros.config import scorer_config
from p2r_ros.core import kernels, objtrack
from p2r_ros.core.demo import _demo_tracker, select_seeds
from p2r_ros.core.geometry import project_points
from p2r_ros.core.track import track_sequence


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def run(tier: str, task: str, demo: int, margins: list[float], frames_too: bool, grow: bool,
        widen: bool = True) -> None:
    data = Path(tier) if Path(tier).is_dir() else Path(f'.cache/bench/tier{tier}')
    frames, truth = _load(data / task / f'demo_{demo:02d}')
    seeds_cfg = scorer_config(object_tracker='icp')
    sel = select_seeds(frames, seeds_cfg)
    body = truth.body_at(sel.seeds)
    on = np.isin(body, truth.moved_bodies) & (np.arange(len(sel.seeds)) < seeds_cfg.grid_size ** 2)
    seg0 = truth.segmentation[0].astype(int) - 1
    moved = np.isin(seg0, truth.moved_bodies)
    true = truth.tracks(sel.seeds[on])
    size = frames[0].size
    scale = np.array([TAPVID_SIZE / size[1], TAPVID_SIZE / size[0]])
    region_near = objtrack.region_near
    variants = [(f'margin {m:g}', m, False) for m in margins] + [('true body only', 4.0, True)]
    for name, margin, pure in variants:
        def carve(points, depth, radius, **kw):
            r = region_near(points, depth, radius, **kw)
            return r & (seg0 == truth.body_at(points[:1])[0]) if pure else r
        objtrack.region_near = carve
        cfg = scorer_config(object_tracker='icp', object_model_margin=margin, object_model_growth=grow,
                            object_model_widen=widen)
        turns: list[np.ndarray] = []  # each fit's rotation from the last pose
        fit = objtrack.ObjectTracker._fit

        def logged(self, obj, frame, hide, inner=None, _fit=fit):
            R0 = obj.R.copy()
            _fit(self, obj, frame, hide, inner)
            turns.append(obj.R @ R0.T)
        grown: list[bool] = []  # of each point the model took in: on a moved body in the frame it was taken in
        grow_fn = objtrack.ObjectTracker._grow

        def logged_growth(self, obj, frame, hide, _grow=grow_fn):
            n = len(obj.X0)
            _grow(self, obj, frame, hide)
            uv = np.rint(project_points(obj.X0[n:] @ obj.R.T + obj.t, frame.K)).astype(int)
            seg = truth.segmentation[len(turns)].astype(int) - 1
            v, u = np.clip(uv[:, 1], 0, seg.shape[0] - 1), np.clip(uv[:, 0], 0, seg.shape[1] - 1)
            grown.extend(np.isin(seg[v, u], truth.moved_bodies).tolist())
            if len(u) and frames_too:
                ids, counts = np.unique(seg[v, u], return_counts=True)
                on_bodies = dict(zip(ids.tolist(), counts.tolist()))
                print(f'  frame {len(turns)}: took in {len(u)} points, on bodies {on_bodies} (moved '
                      f'{list(truth.moved_bodies)})')
        first_sizes: list[int] = []
        start = objtrack.ObjectTracker.start

        def logged_start(self, frame, points, _start=start):
            _start(self, frame, points)
            first_sizes[:] = [len(X) for X in self.models.values()]
        objtrack.ObjectTracker._fit, objtrack.ObjectTracker._grow = logged, logged_growth
        objtrack.ObjectTracker.start = logged_start
        try:
            tracker = oracle_tracker(_demo_tracker(cfg), body[on], size[1], cfg, masks=True)
            tracks, visible = track_sequence(tracker, frames, sel.seeds[on])
        finally:
            objtrack.region_near, objtrack.ObjectTracker._fit, objtrack.ObjectTracker._grow = region_near, fit, grow_fn
            objtrack.ObjectTracker.start = start
        m = tapvid_metrics(tracks, visible, true.tracks, true.visible, size)
        goal = float(np.nanmedian(np.linalg.norm((tracks[-1] - true.tracks[-1]) * scale, axis=1)))
        purity = list(model_purity({g: X[:n] for (g, X), n in zip(tracker.models.items(), first_sizes)},
                                   frames[0].K, moved).values())
        took = f', took in {len(grown)} points, {np.mean(grown) if grown else np.nan:.2f} on a moved body' \
            if grow else ''
        print(f'{tier} {task} demo {demo}, {name}: {int(on.sum())} seeds, model {first_sizes} points{took}, '
              f'purity {np.round(purity, 2).tolist()}; δ_avg / OA / AJ {m["delta_avg"]:.2f} / '
              f'{m["occlusion_accuracy"]:.2f} / {m["average_jaccard"]:.2f}, goal error {goal:.1f} px')
        if frames_too and len(tracker.models) == 1:
            b = truth.moved_bodies[0]
            err = np.linalg.norm((tracks - true.tracks) * scale, axis=2)
            for i in range(1, len(frames)):
                turn = _angle(truth.body_rot[i][b] @ truth.body_rot[i - 1][b].T)
                print(f'  frame {i}: error {np.nanmedian(err[i]):.1f} px, true turn {turn:.1f}°, fitted turn '
                      f'{_angle(turns[i - 1]):.1f}°, visible {visible[i].mean():.2f} '
                      f'(true {true.visible[i].mean():.2f})')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('tier', help='a benchmark tier (its folder .cache/bench/tier<TIER>), or a folder of tasks (bags)')
    ap.add_argument('tasks', nargs='+')
    ap.add_argument('--demo', type=int, default=0)
    ap.add_argument('--margin', type=float, nargs='*', default=[4.0, 0.5, 0.25],
                    help='object_model_margin values (4.0: as built, the hull adds nothing)')
    ap.add_argument('--frames', action='store_true', help='the fit frame by frame (one object)')
    ap.add_argument('--grow', action='store_true', help='with object_model_growth (purity: of the first model)')
    ap.add_argument('--no-widen', dest='widen', action='store_false', help='object_model_widen off')
    args = ap.parse_args()
    kernels.use_compiled()
    for task in args.tasks:
        run(args.tier, task, args.demo, args.margin, args.frames, args.grow, args.widen)


if __name__ == '__main__':
    main()
