"""Point benchmark: each stage of P2R's points measured against the simulator's ground truth.

For every demo of a task (a dataset made by ``p2r-sim dataset``, whose bags carry the ground truth
of :mod:`p2r_ros.sim.truth`):

- selection: the share of kept demo points whose first-frame pixel lies on a body that the demo
  moves (precision), how many points are kept, and the share of moved bodies with at least
  :data:`COVERED_MIN_POINTS` kept points (coverage);
- demo tracking: TAP-Vid's delta_avg, occlusion accuracy and Average Jaccard
  (:func:`~p2r_ros.bench.metrics.tapvid_metrics`) of the kept points, and of every seed on a moved
  body (the oracle's selection, tracked by the same tracker);

and for every rollout scored against that demo:

- matching: the share of matched points within :data:`MATCH_RADIUS_PX` of their true counterpart
  in the rollout's first frame (the same surface point of the same body), over the points whose
  counterpart is visible there; for the kept points and for the oracle's points;
- rollout tracking: TAP-Vid's metrics of the points the scorer tracks from where it matched them,
  and of the oracle's points tracked from their true counterparts.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from p2r_ros.bench.metrics import TAPVID_SIZE, tapvid_metrics
from p2r_ros.config import scorer_config
from p2r_ros.core import kernels
from p2r_ros.core.demo import _demo_tracker, check_frames, demo_from_selection, demo_uses_3d, select_seeds
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.geometry import project_points
from p2r_ros.core.objtrack import object_tracker
from p2r_ros.core.track import make_tracker, track_sequence
from p2r_ros.errors import P2RError
from p2r_ros.sim.dataset import task_dirs

#: A moved body counts as covered with at least this many kept points on it.
COVERED_MIN_POINTS = 3
#: A match is right within this many pixels (the rollout's own) of the true counterpart.
MATCH_RADIUS_PX = 3.0
TAP_KEYS = ('delta_avg', 'occlusion_accuracy', 'average_jaccard')
DEMO_KEYS = TAP_KEYS + ('goal_error_px',)


def _load(path: Path) -> tuple[list, Any]:
    from p2r_ros.io.bag import read_frames
    from p2r_ros.sim.truth import read_truth

    frames = read_frames(path)
    truth = read_truth(path)
    stamps = [f.stamp_ns for f in frames]
    if stamps != truth.stamps_ns.tolist():
        msg = f'bag {path}: the ground truth and the colour frames are stamped differently'
        raise P2RError(msg)
    return frames, truth


def _match_accuracy(matched: np.ndarray, true_uv: np.ndarray, true_visible: np.ndarray) -> float:
    if not true_visible.any():
        return float('nan')
    err = np.linalg.norm(matched[true_visible] - true_uv[true_visible], axis=1)
    return float(np.mean(err <= MATCH_RADIUS_PX))


def _rollout_tracks(scorer: EpisodeScorer, frames: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score a rollout, keeping the scorer's 2-D points: matched ``(n, 2)``, tracks ``(T, n, 2)``, visible."""
    start = scorer.start(frames[0])
    pts, vis = [start.matched_points.copy()], [np.ones(len(start.matched_points), bool)]
    try:
        for f in frames[1:]:
            scorer.step(f)
            pts.append(scorer.points_2d.copy())
            vis.append(scorer.visible.copy())
    finally:
        scorer.abort()
    return start.matched_points, np.stack(pts), np.stack(vis)


def evaluate_demo(demo_path: Path, rollout_paths: list[Path], config: Any) -> dict[str, Any]:
    """Every figure of the module doc for one demo and the rollouts scored against it."""
    frames, truth = _load(demo_path)
    check_frames(frames)
    moved = truth.moved_bodies
    use_3d = demo_uses_3d(frames, config)
    sel = select_seeds(frames, config)
    seed_body = truth.body_at(sel.seeds)
    # The oracle's selection: the grid's seeds on moved bodies (extra seeds depend on the method).
    grid = np.arange(len(sel.seeds)) < config.grid_size ** 2
    on_moved_any = np.isin(seed_body, moved)
    on_moved = on_moved_any & grid
    true = truth.tracks(sel.seeds)
    out: dict[str, Any] = {'demo': demo_path.name, 'seeds': int(len(sel.seeds)), 'oracle_points': int(on_moved.sum()),
                           'moved_bodies': moved, 'counts': sel.counts}
    try:
        demo = demo_from_selection(frames, sel, config, use_3d=use_3d)
    except P2RError as err:
        out['error'] = str(err)
        demo = None
    keep = np.zeros(len(sel.seeds), bool)
    if demo is not None:
        keep[demo.metadata['seed_index']] = True
    kept_on = on_moved_any[keep]
    per_body = {int(b): int((seed_body[keep] == b).sum()) for b in moved}
    out['selection'] = {
        'off_moved': _off_moved(sel, keep & ~on_moved_any, seed_body, truth, true),
        'kept': int(keep.sum()),
        'precision': float(kept_on.mean()) if keep.any() else 0.0,
        'coverage': float(np.mean([per_body[b] >= COVERED_MIN_POINTS for b in moved])) if moved else float('nan'),
        'kept_per_moved_body': per_body,
        'oracle_coverage': float(np.mean([(seed_body[on_moved] == b).sum() >= COVERED_MIN_POINTS for b in moved]))
        if moved else float('nan'),
    }
    size = frames[0].size
    scale = np.array([TAPVID_SIZE / size[1], TAPVID_SIZE / size[0]])

    def tap(sub: np.ndarray, tracks: np.ndarray | None = None, visible: np.ndarray | None = None) -> dict[str, float]:
        tracks = sel.tracks[:, sub] if tracks is None else tracks
        visible = sel.visible[:, sub] if visible is None else visible
        out = tapvid_metrics(tracks, visible, true.tracks[:, sub], true.visible[:, sub], size)
        # The goal: where the points are in the demo's last frame (the reward's target), px at 256x256.
        err = np.linalg.norm((tracks[-1] - true.tracks[-1, sub]) * scale, axis=1)
        out['goal_error_px'] = float(np.nanmedian(err)) if np.isfinite(err).any() else float('nan')
        return out

    if config.object_tracker == 'icp' and on_moved.any():
        # The oracle's points tracked by the object tracker too, grouped by their true bodies.
        oracle = tap(on_moved, *track_sequence(oracle_tracker(_demo_tracker(config), seed_body[on_moved], size[1],
                                                               config, masks=True), frames, sel.seeds[on_moved]))
    else:
        oracle = tap(on_moved)
    out['demo_tracking'] = {'kept': tap(keep), 'kept_on_moved': tap(keep & on_moved_any), 'oracle': oracle}
    rollouts = []
    if demo is not None:
        scorer = EpisodeScorer(demo, config)
        demo_pts = demo.tracks_2d[0]
        oracle_pts = sel.seeds[on_moved]
        for rp in rollout_paths:
            try:
                rframes, rtruth = _load(rp)
            except P2RError as err:
                rollouts.append({'rollout': rp.name, 'error': str(err)})
                continue
            r: dict[str, Any] = {'rollout': rp.name}
            uv, vis, _ = truth.counterpart(rtruth, demo_pts)
            try:
                matched, tracks, tvis = _rollout_tracks(scorer, rframes)
            except P2RError as err:
                rollouts.append({'rollout': rp.name, 'error': str(err)})
                continue
            r['match_kept'] = _match_accuracy(matched, uv, vis)
            rtrue = rtruth.tracks(matched)
            r['tracking_kept'] = tapvid_metrics(tracks, tvis, rtrue.tracks, rtrue.visible, rframes[0].size)
            ouv, ovis, _ = truth.counterpart(rtruth, oracle_pts)
            if len(oracle_pts):
                om = scorer.matcher.match(frames[0].rgb, oracle_pts, rframes[0].rgb).points
                r['match_oracle'] = _match_accuracy(np.asarray(om), ouv, ovis)
                start = ouv[ovis].astype(np.float32)
                if len(start):
                    tracker = oracle_tracker(make_tracker(config), np.asarray(seed_body[on_moved])[ovis],
                                              rframes[0].size[1], config, masks=False)
                    otracks, ovisible = track_sequence(tracker, rframes, start)
                    otrue = rtruth.tracks(start)
                    r['tracking_oracle'] = tapvid_metrics(otracks, ovisible, otrue.tracks, otrue.visible,
                                                          rframes[0].size)
            rollouts.append(r)
    out['rollouts'] = rollouts
    out['rollout_means'] = _rollout_means(rollouts)
    return out


def oracle_tracker(inner: Any, bodies: np.ndarray, width: int, config: Any, *, masks: bool) -> Any:
    """The tracker of the oracle's points: ``inner``, each true body's points one object where ``object_tracker``
    is ``icp`` (:func:`p2r_ros.core.objtrack.object_tracker`)."""
    groups = np.unique(bodies, return_inverse=True)[1]
    use = bool(config.use_agent_mask) if masks else bool(config.agent_occlusion)
    return object_tracker(inner, groups, width, config, use_agent_mask=use)


def model_purity(models: dict[int, np.ndarray], K: np.ndarray, moved: np.ndarray) -> dict[int, float]:
    """The share of each object model's first-frame pixels (:attr:`p2r_ros.core.objtrack.ObjectTracker.models`,
    camera-frame points) that lie on a moved body: ``moved`` is the first frame's ``(H, W)`` bool mask of them."""
    h, w = moved.shape
    out = {}
    for g, X in models.items():
        uv = np.rint(project_points(X, np.asarray(K, np.float64))).astype(int)
        out[g] = float(moved[np.clip(uv[:, 1], 0, h - 1), np.clip(uv[:, 0], 0, w - 1)].mean())
    return out


#: A kept point's track that strays this far (px, the demo's own) from its true track was dragged.
DRAGGED_PX = 3.0


def _off_moved(sel: Any, off: np.ndarray, seed_body: np.ndarray, truth: Any, true: Any) -> dict[str, int]:
    """Why the kept points ``off`` (not on a moved body) were kept: on the agent in the first frame
    (``agent``); their track strayed more than :data:`DRAGGED_PX` from the truth, where something covered
    the point at some frame (``covered_dragged``) or nothing did (``dragged``); or neither (``other``)."""
    idx = np.flatnonzero(off)
    agent = np.isin(seed_body[idx], truth.agent_bodies)
    stray = np.linalg.norm(sel.tracks[:, idx] - true.tracks[:, idx], axis=2)
    dragged = (np.nan_to_num(stray, nan=0.0) > DRAGGED_PX).any(axis=0) & ~agent
    covered = (~true.visible[:, idx]).any(axis=0)
    return {'agent': int(agent.sum()), 'covered_dragged': int((dragged & covered).sum()),
            'dragged': int((dragged & ~covered).sum()), 'other': int((~agent & ~dragged).sum())}


def _rollout_means(rollouts: list[dict[str, Any]]) -> dict[str, Any]:
    def mean(values: list[float]) -> float:
        v = [x for x in values if x is not None and np.isfinite(x)]
        return float(np.mean(v)) if v else float('nan')

    out: dict[str, Any] = {'rollouts': len(rollouts), 'errors': sum('error' in r for r in rollouts)}
    for key in ('match_kept', 'match_oracle'):
        out[key] = mean([r.get(key) for r in rollouts])
    for key in ('tracking_kept', 'tracking_oracle'):
        out[key] = {m: mean([r[key][m] for r in rollouts if key in r]) for m in TAP_KEYS}
    return out


def evaluate_task(task_dir: str, overrides: dict[str, Any] | None = None, max_demos: int = 3,
                  max_rollouts: int | None = None) -> dict[str, Any]:
    """:func:`evaluate_demo` for up to ``max_demos`` demos of one task folder, with its rollouts."""
    kernels.offline_process()
    task_dir = Path(task_dir)
    config = scorer_config(overrides or {})
    t0 = time.monotonic()
    complete = lambda pattern: sorted(p for p in task_dir.glob(pattern) if (p / 'metadata.yaml').is_file())  # noqa: E731
    rollouts = complete('rollout_*')[:max_rollouts]
    demos = []
    for d in complete('demo_*')[:max_demos]:
        try:
            demos.append(evaluate_demo(d, rollouts, config))
        except P2RError as err:
            demos.append({'demo': d.name, 'error': str(err), 'fatal': True})
    return {'task': task_dir.name, 'demos': demos, 'seconds': time.monotonic() - t0}


def evaluate_tier(dataset: str | Path, *, workers: int = 2, tasks: list[str] | None = None, max_demos: int = 3,
                  max_rollouts: int | None = None, overrides: dict[str, Any] | None = None,
                  log: Callable[[str], None] = print) -> dict[str, Any]:
    """:func:`evaluate_task` for every task folder of a dataset, ``workers`` tasks at a time."""
    dataset = Path(dataset)
    dirs = task_dirs(dataset, tasks)
    t0 = time.monotonic()
    results = []
    with mp.get_context('spawn').Pool(max(1, workers)) as pool:
        jobs = [pool.apply_async(evaluate_task, (str(d), overrides, max_demos, max_rollouts)) for d in dirs]
        for d, job in zip(dirs, jobs):
            res = job.get()
            results.append(res)
            log(f'{d.name}: {len(res["demos"])} demos in {res["seconds"]:.0f} s')
    return {'dataset': str(dataset), 'tasks': results, 'seconds': time.monotonic() - t0,
            'overrides': dict(overrides or {}), 'max_demos': max_demos, 'max_rollouts': max_rollouts}


def _demo_row(d: dict[str, Any]) -> dict[str, float]:
    """One demo's headline figures (a demo that failed outright counts as precision and coverage 0)."""
    if d.get('fatal'):
        return {}
    s, dt, rm = d['selection'], d['demo_tracking'], d['rollout_means']
    row = {'precision': s['precision'], 'coverage': s['coverage'], 'kept': s['kept'],
           'oracle_points': d['oracle_points'], 'oracle_coverage': s['oracle_coverage'],
           'match_kept': rm['match_kept'], 'match_oracle': rm['match_oracle']}
    for k, v in s.get('off_moved', {}).items():
        row[f'off_{k}'] = v
    for sub in ('kept', 'kept_on_moved', 'oracle'):
        for m in DEMO_KEYS:
            row[f'demo_{sub}_{m}'] = dt[sub][m]
    for sub in ('kept', 'oracle'):
        for m in TAP_KEYS:
            row[f'rollout_{sub}_{m}'] = rm[f'tracking_{sub}'][m]
    return row


def summarize(tier: dict[str, Any]) -> dict[str, dict[str, float]]:
    """``{task: {figure: mean over demos}}`` plus ``'mean'``, the mean over tasks."""
    out: dict[str, dict[str, float]] = {}
    for t in tier['tasks']:
        rows = [_demo_row(d) for d in t['demos']]
        rows = [r for r in rows if r]
        keys = sorted({k for r in rows for k in r})
        out[t['task']] = {k: float(np.nanmean([r.get(k, np.nan) for r in rows]))
                          if any(np.isfinite(r.get(k, np.nan)) for r in rows) else float('nan') for k in keys}
        out[t['task']]['min_precision'] = float(min((r['precision'] for r in rows), default=float('nan')))
        out[t['task']]['min_coverage'] = float(min((r['coverage'] for r in rows), default=float('nan')))
    tasks = list(out)
    keys = sorted({k for t in tasks for k in out[t]})
    out['mean'] = {k: float(np.nanmean([out[t].get(k, np.nan) for t in tasks])) for k in keys}
    return out


def format_table(summary: dict[str, dict[str, float]], title: str) -> str:
    """Markdown tables of :func:`summarize`'s figures: selection and matching, then tracking."""
    def f(x: float, nd: int = 2) -> str:
        return '-' if x is None or not np.isfinite(x) else f'{x:.{nd}f}'

    lines = [f'### {title}', '',
             '| task | precision (min) | coverage (min) | kept | kept off the moved bodies: on the agent / dragged, '
             'covered / dragged / other | oracle points | matched within 3 px: kept / oracle |',
             '|---|---|---|---|---|---|---|']
    for task, s in summary.items():
        off = ' / '.join(f(s.get(f'off_{k}', np.nan), 1) for k in ('agent', 'covered_dragged', 'dragged', 'other'))
        lines.append(f'| {task} | {f(s["precision"])} ({f(s.get("min_precision", np.nan))}) | '
                     f'{f(s["coverage"])} ({f(s.get("min_coverage", np.nan))}) | {f(s["kept"], 1)} | {off} | '
                     f'{f(s["oracle_points"], 1)} | {f(s["match_kept"])} / {f(s["match_oracle"])} |')
    lines += ['', '| task | demo, kept: δ_avg / OA / AJ / goal error | demo, kept on moved bodies | demo, oracle | '
              'rollouts, kept: δ_avg / OA / AJ | rollouts, oracle |', '|---|---|---|---|---|---|']
    for task, s in summary.items():
        cells = [' / '.join(f(s.get(f'demo_{sub}_{m}', np.nan), 1 if m == 'goal_error_px' else 2) for m in DEMO_KEYS)
                 for sub in ('kept', 'kept_on_moved', 'oracle')]
        cells += [' / '.join(f(s.get(f'rollout_{sub}_{m}', np.nan)) for m in TAP_KEYS) for sub in ('kept', 'oracle')]
        lines.append(f'| {task} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'
