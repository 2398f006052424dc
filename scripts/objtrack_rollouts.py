"""Rollout by rollout, one demo's kept points tracked by the point tracker alone and by the object tracker
(docs/benchmark_findings.md, "The rollouts leave an object the demo's fit held still to the point tracker"). For each rollout: the success flag, and for
``object_tracker`` none and icp the episode return and the median error (px, the rollout's own) of the scored points
in the last frame against the truth, beside their true motion; for icp also the object model's size, the share of
its first-frame pixels on a moved body (purity), and the same end error when the fit starts from the kept points'
true counterparts, and from the oracle's grid seeds on the moved bodies. Last, the ranking of those rollouts by each
tracker's return (AP against success, Spearman against the env's return). An object that the fit held still in the
demo is left to the point tracker in the rollouts; ``--fit-held`` fits it all the same (as before that rule)::

    python scripts/objtrack_rollouts.py A door-open-v3 demo_00 [--rollouts 16] [--fit-held] [--set name=value ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import yaml

from p2r_ros.bench.metrics import average_precision, spearman
from p2r_ros.bench.points import _load, oracle_tracker
from p2r_ros.config import scorer_config
from p2r_ros.core import kernels
from p2r_ros.core.demo import demo_from_selection, demo_uses_3d, select_seeds
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.geometry import project_points
from p2r_ros.core.track import make_tracker, track_sequence
from p2r_ros.sim.dataset import read_summary


def _score(scorer: EpisodeScorer, frames: list) -> tuple[float, np.ndarray, object]:
    """The episode's return, the scored 2-D points ``(T, n, 2)``, and the tracker (the object tracker, if any)."""
    start = scorer.start(frames[0])
    pts = [start.matched_points.copy()]
    tracker = scorer._tracker
    for f in frames[1:]:
        scorer.step(f)
        pts.append(scorer.points_2d.copy())
    return scorer.end().episode_return, np.stack(pts), tracker


def _end_error(tracks: np.ndarray, truth: object, start: np.ndarray) -> tuple[float, float]:
    true = truth.tracks(start)
    err = np.linalg.norm(tracks[-1] - true.tracks[-1], axis=1)
    return float(np.median(err)), float(np.median(np.linalg.norm(true.tracks[-1] - true.tracks[0], axis=1)))


def _tracked_from(config: object, frames: list, truth: object, start: np.ndarray) -> float:
    """The median end error of one object (all of ``start``) tracked by the object tracker from ``start``."""
    if len(start) < 3:
        return float('nan')
    tracker = oracle_tracker(make_tracker(config), np.zeros(len(start), int), frames[0].size[1], config, masks=False)
    tracks, _ = track_sequence(tracker, frames, start.astype(np.float32))
    return _end_error(tracks, truth, start)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('tier')
    parser.add_argument('task')
    parser.add_argument('demo')
    parser.add_argument('--rollouts', type=int, default=16)
    parser.add_argument('--fit-held', action='store_true', help='fit the objects that the demo\'s fit held still')
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE')
    args = parser.parse_args()
    overrides = {k: yaml.safe_load(v) for k, v in (a.split('=', 1) for a in args.set)}
    kernels.use_compiled()
    root = Path(f'.cache/bench/tier{args.tier}') / args.task
    frames, truth = _load(root / args.demo)
    configs = {name: scorer_config({**overrides, 'object_tracker': name}) for name in ('none', 'icp')}
    sel = select_seeds(frames, configs['icp'])  # the demo's selection, once: its seeds give the oracle's too
    demo = demo_from_selection(frames, sel, configs['icp'], use_3d=demo_uses_3d(frames, configs['icp']))
    held = demo.metadata['object_tracker_held_groups']
    if args.fit_held:
        demo.metadata['object_tracker_held_groups'] = []
    grid = np.arange(len(sel.seeds)) < configs['icp'].grid_size ** 2
    oracle_seeds = sel.seeds[np.isin(truth.body_at(sel.seeds), truth.moved_bodies) & grid]
    on = np.isin(truth.body_at(demo.tracks_2d[0]), truth.moved_bodies)
    print(f'{args.demo}: {demo.num_points} kept points, {on.sum()} on moved bodies; {len(oracle_seeds)} oracle seeds; '
          f'groups {None if demo.groups is None else np.unique(demo.groups[demo.groups >= 0]).tolist()}, '
          f'held still by the demo\'s fit {held}{" (fitted all the same)" if args.fit_held and held else ""}')
    scorers = {name: EpisodeScorer(demo, cfg) for name, cfg in configs.items()}
    success, env_return, returns = [], [], {name: [] for name in configs}
    for rp in sorted(root.glob('rollout_*'))[:args.rollouts]:
        rframes, rtruth = _load(rp)
        summary = read_summary(rp)
        success.append(bool(summary['success']))
        env_return.append(float(summary['env_return']))
        line = [f'{rp.name} success={success[-1]!s:5}']
        for name, scorer in scorers.items():
            ret, tracks, tracker = _score(scorer, rframes)
            returns[name].append(ret)
            err, moved = _end_error(tracks, rtruth, tracks[0])
            line.append(f'{name}: return {ret:8.3f} end error {err:5.1f} px (true motion {moved:5.1f})')
            models = getattr(tracker, '_objects', {})
            if models:
                purity = [np.isin(rtruth.body_at(project_points(o.X0, tracker._K)), truth.moved_bodies).mean()
                          for o in models.values()]
                uv, vis, _ = truth.counterpart(rtruth, demo.tracks_2d[0][on])
                ouv, ovis, _ = truth.counterpart(rtruth, oracle_seeds)
                line.append(f'model {sum(len(o.X0) for o in models.values())} pts, purity {np.mean(purity):.2f}; '
                            f'from the true counterparts {_tracked_from(configs["icp"], rframes, rtruth, uv[vis]):5.1f}, '
                            f'the oracle seeds {_tracked_from(configs["icp"], rframes, rtruth, ouv[ovis]):5.1f}')
        print(' | '.join(line), flush=True)
    for name, r in returns.items():
        print(f'object_tracker {name}: AP {average_precision(np.array(r), np.array(success)):.3f}, '
              f'Spearman with the env return {spearman(np.array(r), np.array(env_return)):.3f} '
              f'over {len(r)} rollouts')


if __name__ == '__main__':
    main()
