"""Where the gap between P2R and the oracle goes: each stage of the pipeline replaced by the simulator's truth.

The stages (:data:`STAGES`):

- ``selection``: the demo's kept points, or the grid seeds that lie on a body the demo moves (the truth);
- ``demo_tracks``: the kept points' tracks through the demo (their last frame is the goal), or their true tracks;
- ``matches``: where the rollout's first frame has the kept points, or their true counterparts there;
- ``rollout_tracks``: the scorer's tracks of its matched points through the rollout, or their true tracks.

A variant (:data:`VARIANTS`) replaces some stages by the truth and keeps the rest; every variant scores
every rollout with the same :class:`~p2r_ros.core.episode.EpisodeScorer` (2-D points, its alignment and
reward) and is measured as ``p2r-bench quality`` measures a method (AP, Spearman of the episode return and
per step). So the difference between two variants is what the replaced stage costs.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from p2r_ros.config import scorer_config
from p2r_ros.core import kernels
from p2r_ros.core.demo import SeedSelection, check_frames, demo_from_selection, select_seeds
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.match import MatchResult
from p2r_ros.core.track import TrackStep
from p2r_ros.errors import P2RError
from p2r_ros.sim.dataset import task_dirs

STAGES = ('selection', 'demo_tracks', 'matches', 'rollout_tracks')
#: name -> the stages it takes from the truth. One stage at a time, then one more at a time.
VARIANTS: dict[str, tuple[str, ...]] = {
    'ours': (),
    'true_selection': ('selection',),
    'true_demo_tracks': ('demo_tracks',),
    'true_matches': ('matches',),
    'true_rollout_tracks': ('rollout_tracks',),
    'true_selection+demo_tracks': ('selection', 'demo_tracks'),
    'true_selection+demo_tracks+matches': ('selection', 'demo_tracks', 'matches'),
    'all_true': STAGES,
}


class TruthMatcher:
    """A matcher that answers with given points (the true counterparts), all with confidence 1."""

    name = 'truth'

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.asarray(points, np.float32)

    def match(self, demo_rgb: np.ndarray, demo_points: np.ndarray, rollout_rgb: np.ndarray, **_: Any) -> MatchResult:
        return MatchResult(self.points.copy(), np.ones(len(self.points), np.float32))


def true_tracks(truth: Any, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The true ``(T, n, 2)`` tracks and ``(T, n)`` visibility of ``(n, 2)`` pixels of ``truth``'s first frame; a point
    with no surface (NaN) stays where it was given."""
    pts = np.asarray(points, np.float64)
    tt = truth.tracks(pts)
    tracks = tt.tracks.copy()
    bad = ~np.isfinite(tracks).all(-1)
    tracks[bad] = np.broadcast_to(pts[None], tracks.shape)[bad]
    return tracks, tt.visible


class TruthTracker:
    """A tracker that replays the true tracks of whatever points it is started on (``truth``: the rollout's)."""

    name = 'truth'
    latency_frames = 0

    def __init__(self, truth: Any) -> None:
        self.truth = truth
        self._tracks: np.ndarray | None = None
        self._vis: np.ndarray | None = None
        self._t = 0

    def start(self, frame: Any, points: np.ndarray) -> None:
        tracks, self._vis = true_tracks(self.truth, points)
        self._tracks, self._t = tracks.astype(np.float32), 0

    def step(self, frame: Any) -> TrackStep:
        self._t = min(self._t + 1, len(self._tracks) - 1)
        return TrackStep(self._tracks[self._t].copy(), self._vis[self._t].copy())


def _selection(sel: SeedSelection, truth: Any, config: Any, stages: tuple[str, ...]) -> SeedSelection | None:
    """``sel`` with its kept points and their tracks taken from the truth where ``stages`` say so. The selection's
    own points keep their objects (the groups that the rollout's rigid filter and object tracker use); the true
    selection's points have none, as the oracle's; 3-D tracks stay where the tracks are ours."""
    keep, group = sel.keep.copy(), sel.group
    if 'selection' in stages:
        grid = np.arange(len(sel.seeds)) < config.grid_size ** 2
        keep = np.isin(truth.body_at(sel.seeds), truth.moved_bodies) & grid
        group = None
    if not keep.any():
        return None
    tracks, visible = sel.tracks.copy(), sel.visible.copy()
    tracks_3d = sel.tracks_3d
    if 'demo_tracks' in stages:
        tracks[:, keep], visible[:, keep] = true_tracks(truth, sel.seeds[keep])
        tracks_3d = None
    return SeedSelection(sel.seeds, tracks, visible, keep, dict(sel.counts), group=group, tracks_3d=tracks_3d)


def evaluate_task(task_dir: str, variants: tuple[str, ...] = tuple(VARIANTS), max_demos: int = 3,
                  max_rollouts: int | None = None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every variant on one task: the quality metrics of each, averaged over the demos."""
    from p2r_ros.bench.points import _load
    from p2r_ros.bench.quality import _mean_over_demos, _metrics, load_episode

    kernels.offline_process()
    task_dir = Path(task_dir)
    config = scorer_config({'point_dims': '2d', **(overrides or {})})
    t0 = time.monotonic()
    complete = lambda pattern: sorted(p for p in task_dir.glob(pattern) if (p / 'metadata.yaml').is_file())  # noqa: E731
    rollout_paths = complete('rollout_*')[:max_rollouts]
    rollouts = [load_episode(p) for p in rollout_paths]
    rtruths = [_load(p)[1] for p in rollout_paths]
    per: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    errors: list[str] = []
    for dp in complete('demo_*')[:max_demos]:
        frames, truth = _load(dp)
        check_frames(frames)
        sel = select_seeds(frames, config)
        for v in variants:
            stages = VARIANTS[v]
            s = _selection(sel, truth, config, stages)
            if s is None:
                errors.append(f'{v} {dp.name}: no point kept')
                continue
            try:
                demo = demo_from_selection(frames, s, config, use_3d=False)
            except P2RError as err:
                errors.append(f'{v} {dp.name}: {err}')
                continue
            curves = []
            for ep, rtruth in zip(rollouts, rtruths):
                matcher = tracker = None
                if 'matches' in stages:
                    uv, vis, _ = truth.counterpart(rtruth, demo.tracks_2d[0])
                    uv = np.where(np.isfinite(uv), uv, demo.tracks_2d[0])
                    matcher = TruthMatcher(uv)
                if 'rollout_tracks' in stages:
                    tracker = TruthTracker(rtruth)
                try:
                    curves.append(EpisodeScorer(demo, config, tracker=tracker, matcher=matcher).score(ep.frames).rewards)
                except P2RError as err:
                    errors.append(f'{v} {dp.name} {ep.name}: {err}')
                    curves.append(np.full(len(ep.frames), np.nan))
            per[v].append(_metrics(curves, rollouts))
    return {'task': task_dir.name, 'rollouts': len(rollouts), 'errors': errors, 'seconds': time.monotonic() - t0,
            'variants': {v: _mean_over_demos(r) for v, r in per.items()}}


def evaluate_tier(dataset: str | Path, *, workers: int = 2, tasks: list[str] | None = None, max_demos: int = 3,
                  max_rollouts: int | None = None, overrides: dict[str, Any] | None = None,
                  variants: tuple[str, ...] = tuple(VARIANTS), log: Callable[[str], None] = print) -> dict[str, Any]:
    """:func:`evaluate_task` for every task of a dataset, ``workers`` tasks at a time."""
    dirs = task_dirs(Path(dataset), tasks)
    t0 = time.monotonic()
    results = []
    with mp.get_context('spawn').Pool(max(1, workers)) as pool:
        jobs = [pool.apply_async(evaluate_task, (str(d), variants, max_demos, max_rollouts, overrides)) for d in dirs]
        for d, job in zip(dirs, jobs):
            res = job.get()
            results.append(res)
            log(f'{d.name}: {len(variants)} variants in {res["seconds"]:.0f} s'
                + (f', {len(res["errors"])} errors' if res['errors'] else ''))
    return {'dataset': str(dataset), 'tasks': results, 'seconds': time.monotonic() - t0, 'variants': list(variants),
            'overrides': dict(overrides or {}), 'max_demos': max_demos, 'max_rollouts': max_rollouts}


def summarize(tier: dict[str, Any]) -> dict[str, dict[str, float]]:
    """``{variant: {metric: mean over tasks}}`` over all rollouts."""
    out = {}
    for v in tier['variants']:
        vals = [t['variants'][v]['all'] for t in tier['tasks'] if t['variants'].get(v)]
        out[v] = {k: float(np.nanmean([x[k] for x in vals])) if vals else float('nan')
                  for k in ('ap', 'spearman_episode', 'spearman_step')}
    return out


def format_table(summary: dict[str, dict[str, float]], title: str, oracle: dict[str, float] | None = None) -> str:
    """A markdown table of :func:`summarize`: each variant's AP, Spearman per episode and per step."""
    f = lambda x: '-' if x is None or not np.isfinite(x) else f'{x:.3f}'  # noqa: E731
    lines = [f'### {title}', '', '| variant (stages from the truth) | AP | ρ episode | ρ step |', '|---|---|---|---|']
    for v, s in summary.items():
        stages = ', '.join(VARIANTS.get(v, ())) or 'none'
        lines.append(f'| {v} ({stages}) | {f(s["ap"])} | {f(s["spearman_episode"])} | {f(s["spearman_step"])} |')
    if oracle:
        lines.append(f'| oracle (`p2r-bench quality`: true 3-D object points) | {f(oracle["ap"])} | '
                     f'{f(oracle["spearman_episode"])} | {f(oracle["spearman_step"])} |')
    return '\n'.join(lines) + '\n'
