"""Rescoring recorded episodes against one demo: scoring, worker pools and Ray, outputs and plots.

The library behind ``p2r-rescore`` (:mod:`p2r_ros.cli.rescore` parses its arguments and prints) and
the throughput bench. An episode is scored by :func:`score_episode` from a :class:`RescoreJob` into
an :class:`EpisodeResult`, in this process, a pool of worker processes or a Ray task; its frames
are read by :class:`p2r_ros.io.bag.BagFrameReader`, whose pairer is the live node's, and scored by
:class:`p2r_ros.core.EpisodeScorer`, the live node's scorer, so rewards are the node's for the same
frames. :func:`rescore` runs a whole folder and writes the outputs:

- ``rewards.csv``: episode, step, stamp_ns, reward (one row per frame; episodes in the order given);
- ``summary.csv``: episode, path, dims, frames, return, rank [, sim_return, sim_success], best first, ranked
  within each unit (``dims`` 3: metres, 2: pixels; episodes of different units are never ranked together);
- ``top_k.txt``, ``errors.json``, ``plots/`` and, on request, reward bags (``bags/``);
- ``records/``: one JSON record per scored episode, written as it finishes: what ``--resume`` reuses.

Every file is written atomically (:mod:`p2r_ros.io.atomic`); the run's outputs (``rewards.csv``,
``summary.csv``, ``top_k.txt``, ``errors.json``, ``plots/rewards.png``) are removed when it starts and
written when it ends, from the records, so a run killed at any point leaves no outputs of an earlier run
beside its own, and a resumed run writes the same bytes as one never killed.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import itertools
import json
import math
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from p2r_ros import __version__
from p2r_ros.core.reward import value_order_correlation
from p2r_ros.errors import OutputError, P2RError
from p2r_ros.io import atomic
from p2r_ros.io.bag import CameraTopics
from p2r_ros.io.sync import DEFAULT_TOLERANCE_S

REWARDS_HEADER = ['episode', 'step', 'stamp_ns', 'reward']
SUMMARY_HEADER = ['episode', 'path', 'dims', 'frames', 'return', 'rank', 'voc']
#: What a run writes when it ends (removed when it starts), and where its per-episode parts go.
FINAL_OUTPUTS = ('rewards.csv', 'summary.csv', 'top_k.txt', 'errors.json', 'plots/rewards.png')
RECORDS, PARTIAL_BAGS = 'records', 'bags/.partial'
RECORD_FORMAT = 1
UNITS = {2: 'pixels', 3: 'metres'}
SIM_TOPICS = ('/sim/reward', '/sim/success')  # the sim recorder's engineered reward and success flag
#: Frames decoded before they are scored, a chunk at a time: scoring runs faster on a warm cache than
#: interleaved with decoding (the rewards are the same).
READ_CHUNK_FRAMES = 16


@dataclass(frozen=True)
class RescoreJob:
    """One episode to score.

    Attributes:
        episode: its name in the outputs.
        path: the bag.
        demo: the prepared demo (``.npz``).
        config: the :class:`p2r_ros.config.ScorerConfig`.
        topics: the camera topics in the bag.
        tolerance_s: the pairing tolerance (s).
        write_bags: a folder to write the episode's reward bag into, or None.
        sidecar: with ``write_bags``, a bag with the reward topics only.
        hash_source: record the sha256 of the bag's files (what ``--resume`` checks).
    """

    episode: str
    path: str
    demo: str
    config: Any
    topics: CameraTopics = CameraTopics()
    tolerance_s: float = DEFAULT_TOLERANCE_S
    write_bags: str | None = None
    sidecar: bool = False
    hash_source: bool = False


@dataclass
class EpisodeResult:
    """What scoring one episode gave; ``error`` says why it could not be scored.

    Attributes:
        rewards, stamps: one per frame (reward in m for 3-D points, px for 2-D; stamps in ns).
        matched_points: ``(n, 2)`` px of the demo's points in the first frame; ``inliers`` ``(n,) bool``.
        first_rgb: ``(H, W, 3) uint8``, the first frame (for the match figure).
        sim_return, sim_success: the simulator's mean reward and last success flag, when the bag has them.
        rank: 1 for the best episode of its units (``dims``), set by :func:`write_summary`.
        source_sha256: the bag's content hash, when the job asked for it.
        truncated: the bag ended mid-record; the frames before the cut were scored.
        resumed: taken from the record of an earlier run (``--resume``), not scored again.
    """

    episode: str
    path: str
    problems: list[str] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0
    frames: int = 0
    rewards: list[float] = field(default_factory=list)
    stamps: list[int] = field(default_factory=list)
    episode_return: float = math.nan
    dims: int = 0
    points: int = 0
    matcher: str = ''
    matched_points: np.ndarray | None = None
    inliers: np.ndarray | None = None
    first_rgb: np.ndarray | None = None
    sim_return: float | None = None
    sim_success: bool | None = None
    reward_bag: str | None = None
    rank: int | None = None
    source_sha256: str = ''
    truncated: bool = False
    resumed: bool = False


@dataclass
class RescoreRun:
    """The scored episodes, best first within each unit (``ranked``), those that could not be scored
    (``failed``), and what the caller should tell the user (``notes``)."""

    ranked: list[EpisodeResult]
    failed: list[EpisodeResult]
    notes: list[str] = field(default_factory=list)


def episode_names(bags: Sequence[Path]) -> list[str]:
    """Short unique names: the shortest trailing part of each bag's path that tells it from the others
    (``rollout_000``; ``drawer/rollout_000`` beside ``door/rollout_000``), and ``~2``, ``~3`` ... after the name
    of a path given again."""
    paths = [Path(b).resolve() for b in bags]
    distinct = list(dict.fromkeys(paths))
    parts = [p.parts[1:] if p.is_absolute() else p.parts for p in distinct]
    depth = [1] * len(distinct)
    while True:
        names = ['/'.join(p[-d:]) for p, d in zip(parts, depth)]
        clash = {n for n in names if names.count(n) > 1}
        grow = [i for i, n in enumerate(names) if n in clash and depth[i] < len(parts[i])]
        if not grow:
            break
        for i in grow:
            depth[i] += 1
    short = dict(zip(distinct, names))
    out: list[str] = []
    for name in (short[p] for p in paths):
        unique, k = name, 1
        while unique in out:
            k += 1
            unique = f'{name}~{k}'
        out.append(unique)
    return out


def _in_chunks(frames: Iterable[Any], n: int) -> Iterator[Any]:
    """The items of ``frames``, pulled ``n`` at a time."""
    it = iter(frames)
    while chunk := list(itertools.islice(it, n)):
        yield from chunk


@functools.lru_cache(maxsize=2)
def _load_demo_file(path: str, mtime_ns: int, size: int) -> Any:
    from p2r_ros.core.demo import load_demo_npz

    return load_demo_npz(path)


def _load_demo(path: str) -> Any:
    """The prepared demo at ``path``, read once per worker process (and again when the file changes)."""
    try:
        st = os.stat(path)
    except OSError:
        st = None  # missing: load_demo_npz says so in its own words
    return _load_demo_file(path, st.st_mtime_ns if st else -1, st.st_size if st else -1)


def score_episode(job: RescoreJob) -> EpisodeResult:
    """Score one bag (in this process, a pool worker or a Ray task). Never raises for bad input."""
    from p2r_ros.core import kernels
    from p2r_ros.core.episode import EpisodeScorer
    from p2r_ros.io.bag import BagFrameReader, source_hash, write_reward_bag

    kernels.offline_process()  # in whichever process runs it: this one, a pool worker, a Ray worker
    t0 = time.monotonic()
    out = EpisodeResult(job.episode, job.path)
    try:
        if job.hash_source:
            out.source_sha256 = source_hash(job.path)
        scorer = EpisodeScorer(_load_demo(job.demo), job.config)
        start_warnings: tuple[str, ...] = ()
        with BagFrameReader(job.path, job.topics, tolerance_s=job.tolerance_s, scalar_topics=SIM_TOPICS,
                            undistort=job.config.undistort) as reader:
            try:
                for frame in _in_chunks(reader.frames(), READ_CHUNK_FRAMES):
                    if out.first_rgb is None:
                        out.first_rgb = frame.rgb
                        start = scorer.start(frame)
                        r = start.reward
                        out.matched_points, out.inliers = start.matched_points, start.alignment.inliers
                        out.matcher, start_warnings = start.matcher, start.warnings
                    else:
                        r = scorer.step(frame)
                    out.rewards.append(r)
                    out.stamps.append(frame.stamp_ns)
            finally:
                out.problems = reader.problems + [f'bag {job.path}: {w}' for w in start_warnings]
                out.truncated = reader.truncated
        if out.first_rgb is None:
            raise P2RError(f'bag {job.path} has no frames on {job.topics.color}')
        record = scorer.end()
        out.frames, out.episode_return = len(out.rewards), record.episode_return
        out.dims, out.points = record.dims, record.num_points
        if record.rewards_limited:  # rewards.csv has every reward; the record's history is not what it uses
            out.problems.append(f'bag {job.path}: {record.limit_note}')
        sim_r, sim_s = reader.scalars['/sim/reward'], reader.scalars['/sim/success']
        if sim_r:
            out.sim_return = float(np.mean([v for _, v in sim_r]))
        if sim_s:
            out.sim_success = bool(sim_s[-1][1])
        if job.write_bags:
            # Written aside and renamed into place: a bag in bags/ is complete, whenever the run is killed.
            dest = Path(job.write_bags) / job.episode
            partial = Path(job.write_bags) / '.partial' / job.episode
            try:
                shutil.rmtree(partial, ignore_errors=True)
                partial.parent.mkdir(parents=True, exist_ok=True)
                write_reward_bag(job.path, partial, list(zip(out.stamps, out.rewards)), record.episode_return,
                                 copy=not job.sidecar)
                shutil.rmtree(dest, ignore_errors=True)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(partial, dest)
                out.reward_bag = str(dest)
            except Exception as err:  # the episode is scored: keep it, and say why it has no reward bag
                shutil.rmtree(partial, ignore_errors=True)
                reason = str(err).strip().splitlines()[0] if str(err).strip() else 'no reason given'
                hint = ('try --sidecar, which writes the reward topics alone' if not job.sidecar else
                        'check the bag and the space left on the disk')
                out.problems.append(f'bag {job.path}: scored, but no reward bag was written ({type(err).__name__}: '
                                    f'{reason}); {hint}')
    except P2RError as err:
        out.error = str(err)
    out.seconds = time.monotonic() - t0
    return out


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` fresh (spawned) processes for :func:`score_episode`."""
    import multiprocessing as mp

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context('spawn'), initializer=_init_worker)


def _init_worker() -> None:
    """Load the compiled kernels before the worker's first episode."""
    from p2r_ros.core import kernels

    kernels.use_compiled()


def run_local(jobs: Sequence[RescoreJob], workers: int, *,
              pool: ProcessPoolExecutor | None = None) -> Iterator[EpisodeResult]:
    """Score ``jobs`` in this process (``workers`` <= 1) or on a process pool, yielding results as they finish.

    ``pool``: an already started pool to use (it is left running); by default one is made and shut down.
    """
    if workers <= 1 and pool is None:
        for job in jobs:
            yield score_episode(job)
        return
    own = pool is None
    pool = worker_pool(workers) if own else pool
    futures = [pool.submit(score_episode, j) for j in jobs]
    try:
        for f in as_completed(futures):
            yield f.result()
    except BaseException:
        for f in futures:
            f.cancel()
        raise
    finally:
        if own:
            pool.shutdown(wait=True, cancel_futures=True)


def run_ray(jobs: Sequence[RescoreJob], address: str) -> Iterator[EpisodeResult]:
    """Score ``jobs`` as Ray tasks on the cluster at ``address`` ('auto', 'local' or host:port)."""
    try:
        import ray
    except ImportError as err:
        raise P2RError('--ray needs Ray: pip install "ray" (the optional extra p2r_ros[ray])') from err
    if not ray.is_initialized():
        ray.init(address=None if address == 'local' else address, include_dashboard=False,
                 log_to_driver=False, ignore_reinit_error=True)
    remote = ray.remote(score_episode)
    pending = [remote.remote(j) for j in jobs]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])


def write_summary(out: Path, results: Sequence[EpisodeResult], top_k: int | None) -> tuple[list[EpisodeResult], list[str]]:
    """summary.csv and top_k.txt from the scored episodes; sets their ranks. Returns them as listed, and notes.

    Episodes are ranked within their units only: returns in metres (3-D points) and in pixels (2-D) do not
    compare. The units most episodes were scored in come first (3-D on a tie), and top_k.txt takes its
    episodes from them; a note says so when there is more than one.
    """
    good = [r for r in results if r.error is None]
    groups: dict[int, list[EpisodeResult]] = {}
    for r in good:
        groups.setdefault(r.dims, []).append(r)
    order = sorted(groups, key=lambda d: (-len(groups[d]), -d))
    ranked: list[EpisodeResult] = []
    for dims in order:
        members = sorted(groups[dims], key=lambda r: (-r.episode_return, r.episode))
        for rank, r in enumerate(members, start=1):
            r.rank = rank
        ranked += members
    notes = []
    if len(order) > 1:
        counts = ' and '.join(f'{len(groups[d])} in {d}-D ({UNITS.get(d, "?")})' for d in order)
        minority = ', '.join(r.episode for d in order[1:] for r in groups[d][:5])
        notes.append(f'the episodes were scored in different units, {counts}: each unit is ranked on its own (the '
                     f'dims column), and top_k.txt takes from the {order[0]}-D ones. Scored in other units: {minority}'
                     f'{" ..." if sum(len(groups[d]) for d in order[1:]) > 5 else ""} (check their depth and '
                     'camera_info topics, or score every episode in 2-D with --set point_dims=2d)')
    has_sim = any(r.sim_return is not None for r in good)
    header = SUMMARY_HEADER + (['sim_return', 'sim_success'] if has_sim else [])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(header)
    for r in ranked:
        voc = value_order_correlation(np.asarray(r.rewards))
        row = [r.episode, r.path, r.dims, r.frames, repr(float(r.episode_return)), r.rank,
               '' if np.isnan(voc) else f'{voc:.4f}']
        if has_sim:
            row += ['' if r.sim_return is None else repr(r.sim_return), '' if r.sim_success is None else r.sim_success]
        w.writerow(row)
    atomic.write_text(out / 'summary.csv', buf.getvalue())
    if top_k is not None:
        best = [r for r in ranked if r.dims == order[0]][:top_k] if order else []
        atomic.write_text(out / 'top_k.txt', ''.join(f'{r.path}\n' for r in best))
    return ranked, notes


def write_rewards(out: Path, results: Sequence[EpisodeResult]) -> None:
    """rewards.csv: one row per frame of each scored episode, in the order of ``results``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(REWARDS_HEADER)
    for res in results:
        for step, (stamp, r) in enumerate(zip(res.stamps, res.rewards)):
            w.writerow([res.episode, step, stamp, repr(float(r))])
    atomic.write_text(out / 'rewards.csv', buf.getvalue())


def _file_name(episode: str) -> str:
    """An episode's name as one file name (``task/rollout_000`` -> ``task__rollout_000``)."""
    return episode.replace(os.sep, '__')


def write_reward_curves(out: Path, ranked: Sequence[EpisodeResult]) -> None:
    """``plots/rewards.png``: every reward curve over normalised time."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    known = any(r.sim_success is not None for r in ranked)
    cmap = plt.get_cmap('viridis')
    worst = max((r.rank for r in ranked), default=1)
    for r in ranked:
        t = np.linspace(0, 1, len(r.rewards))
        if known:
            color = 'tab:green' if r.sim_success else 'tab:red'
        else:
            color = cmap(1 - (r.rank - 1) / max(1, worst - 1))
        ax.plot(t, r.rewards, color=color, alpha=0.8, lw=1.2)
    ax.set_xlabel('normalized time')
    ax.set_ylabel('P2R reward (-goal distance; m for 3-D, px for 2-D)')
    ax.set_title('reward curves' + (' (green: success, red: failure)' if known else ' (yellow: best rank)'))
    fig.tight_layout()
    with atomic.atomic_path(out / 'plots' / 'rewards.png') as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def write_match_plot(out: Path, result: EpisodeResult, demo_rgb: np.ndarray, demo_points: np.ndarray) -> None:
    """``plots/<episode>.png``: the demo's points matched into the episode's first frame."""
    import cv2

    img = match_figure(demo_rgb, demo_points, np.asarray(result.first_rgb, np.uint8),
                       np.asarray(result.matched_points, np.float32), np.asarray(result.inliers, bool))
    with atomic.atomic_path(out / 'plots' / f'{_file_name(result.episode)}.png') as tmp:
        if not cv2.imwrite(str(tmp), img[..., ::-1]):
            msg = (f'could not write the match figure of {result.episode} into {out / "plots"} (is the disk full?); '
                   f'{RESUME_HINT}')
            raise OutputError(msg)


def match_figure(demo_rgb: np.ndarray, demo_pts: np.ndarray, roll_rgb: np.ndarray, roll_pts: np.ndarray,
                 inliers: np.ndarray, height: int = 384) -> np.ndarray:
    """Demo and rollout first frames side by side, matched points joined by lines (RGB, ``height`` px)."""
    import cv2

    sa, sb = height / demo_rgb.shape[0], height / roll_rgb.shape[0]
    a = cv2.resize(demo_rgb, None, fx=sa, fy=sa, interpolation=cv2.INTER_NEAREST)
    b = cv2.resize(roll_rgb, None, fx=sb, fy=sb, interpolation=cv2.INTER_NEAREST)
    canvas = np.hstack([a, b]).copy()
    off = a.shape[1]
    for p, q, inl in zip(demo_pts, roll_pts, inliers):
        pa = (int(round(p[0] * sa)), int(round(p[1] * sa)))
        pb = (int(round(q[0] * sb)) + off, int(round(q[1] * sb)))
        color = (0, 220, 0) if inl else (230, 40, 40)
        cv2.line(canvas, pa, pb, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, pa, 3, color, -1)
        cv2.circle(canvas, pb, 3, color, -1)
    return canvas


# -- records: what --resume reuses ---------------------------------------------------------------

def run_key(demo_path: str | Path, cfg: Any, topics: CameraTopics, tolerance_s: float) -> str:
    """What makes two runs' rewards for the same bag equal: the demo's content, the configuration, the topics,
    the pairing tolerance and the p2r_ros version (sha256)."""
    from p2r_ros.config import config_to_dict
    from p2r_ros.io.bag import source_hash

    what = {'demo': source_hash(demo_path), 'config': config_to_dict(cfg), 'topics': topics.__dict__,
            'tolerance_s': tolerance_s, 'version': __version__}
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()


def _record_path(out: Path, episode: str) -> Path:
    return out / RECORDS / f'{_file_name(episode)}.json'


def write_record(out: Path, res: EpisodeResult, key: str, *, sidecar: bool) -> None:
    """``records/<episode>.json``: the scored episode, with the run key and the bag's content hash."""
    rec = {'format': RECORD_FORMAT, 'key': key, 'episode': res.episode, 'path': res.path,
           'resolved': str(Path(res.path).resolve()), 'sha256': res.source_sha256, 'frames': res.frames,
           'rewards': [float(r) for r in res.rewards], 'stamps': [int(t) for t in res.stamps],
           'episode_return': float(res.episode_return), 'dims': res.dims, 'points': res.points, 'matcher': res.matcher,
           'matched_points': np.asarray(res.matched_points, float).tolist(),
           'inliers': np.asarray(res.inliers, bool).tolist(), 'sim_return': res.sim_return,
           'sim_success': res.sim_success, 'reward_bag': res.reward_bag, 'sidecar': sidecar,
           'problems': res.problems, 'truncated': res.truncated}
    atomic.write_text(_record_path(out, res.episode), json.dumps(rec))


def reusable(out: Path, job: RescoreJob, key: str, *, plots: bool) -> EpisodeResult | None:
    """The result of ``job`` recorded by an earlier run, if it still holds: the same run key, bag path and bag
    content, and the reward bag and match figure this run asks for are there. None when it must be scored."""
    from p2r_ros.io.bag import source_hash

    path = _record_path(out, job.episode)
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get('format') != RECORD_FORMAT or rec.get('key') != key:
        return None
    if rec.get('episode') != job.episode or rec.get('resolved') != str(Path(job.path).resolve()):
        return None
    if job.write_bags and (not rec.get('reward_bag') or rec.get('sidecar') != job.sidecar or
                           not (Path(rec['reward_bag']) / 'metadata.yaml').is_file()):
        return None
    if plots and not (out / 'plots' / f'{_file_name(job.episode)}.png').is_file():
        return None
    try:
        if rec.get('sha256') != source_hash(job.path):
            return None
    except OSError:
        return None
    return EpisodeResult(
        episode=job.episode, path=job.path, problems=list(rec['problems']), frames=rec['frames'],
        rewards=list(rec['rewards']), stamps=list(rec['stamps']), episode_return=rec['episode_return'],
        dims=rec['dims'], points=rec['points'], matcher=rec.get('matcher', ''), matched_points=np.asarray(rec['matched_points'], np.float32),
        inliers=np.asarray(rec['inliers'], bool), sim_return=rec['sim_return'], sim_success=rec['sim_success'],
        reward_bag=rec['reward_bag'] if job.write_bags else None, source_sha256=rec['sha256'],
        truncated=rec['truncated'], resumed=True)


def check_out_dir(out: Path) -> None:
    """Make ``out`` and check that files can be written in it, before any work; an :class:`OutputError` says
    what is wrong (a file in the way, a read-only or full disk, no permission)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f'--out {out} is a file, not a folder; give a folder (it is created if missing)')
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f'.p2r-write-check-{os.getpid()}'
        probe.write_bytes(b'ok')
        probe.unlink()
    except OSError as err:
        raise OutputError(f'cannot write into --out {out} ({err.strerror or err}); give a folder you can write '
                          'to, on a disk with space') from None


def _start_outputs(out: Path, *, resume: bool) -> int:
    """Clear what a run rewrites: the outputs of an earlier run, temporary files and partial reward bags a
    killed run left, and (without ``resume``) the records, plots and reward bags, so that the outputs are this
    run's alone. Returns the records removed."""
    if not resume:
        for folder in ('plots', 'bags'):
            shutil.rmtree(out / folder, ignore_errors=True)
    for name in FINAL_OUTPUTS:
        (out / name).unlink(missing_ok=True)
    for folder in (out, out / RECORDS, out / 'plots'):
        atomic.remove_temporaries(folder)
    shutil.rmtree(out / PARTIAL_BAGS, ignore_errors=True)
    removed = 0
    if not resume and (out / RECORDS).is_dir():
        for f in (out / RECORDS).glob('*.json'):
            f.unlink()
            removed += 1
    return removed


def rescore(demo_path: str | Path, bags: Sequence[Path], out: Path, *, cfg: Any, topics: CameraTopics,
            tolerance_s: float = DEFAULT_TOLERANCE_S, workers: int = 1, ray_address: str | None = None,
            top_k: int | None = None, write_bags: bool = False, sidecar: bool = False, plots: bool = True,
            resume: bool = False, unusable: Sequence[tuple[str, str]] = (),
            on_result: Callable[[EpisodeResult], None] = lambda r: None) -> RescoreRun:
    """Score ``bags`` (:func:`p2r_ros.io.bag.search_bags` expands folders) against the demo and write the outputs
    into ``out``.

    ``resume``: episodes whose record from an earlier run into ``out`` still holds (:func:`reusable`) are taken
    from it, not scored again. ``unusable``: paths that hold no bag, with the reason (they are reported as
    failed). ``on_result`` is called as each episode finishes (a progress bar; its problems and error to report).
    """
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.demo_source import load_demo

    check_out_dir(out)
    removed = _start_outputs(out, resume=resume)
    demo = load_demo(demo_path, cfg, topics, tolerance_s=tolerance_s)
    with atomic.atomic_path(out / 'demo.npz') as tmp:
        save_demo(demo, tmp)
    prepared = out / 'demo.npz'
    key = run_key(demo_path, cfg, topics, tolerance_s)
    jobs = [RescoreJob(episode=n, path=str(b), demo=str(prepared), config=cfg, topics=topics, tolerance_s=tolerance_s,
                       write_bags=str(out / 'bags') if write_bags else None, sidecar=sidecar, hash_source=True)
            for n, b in zip(episode_names(bags), bags)]
    notes = [f'{removed} episode record(s) of an earlier run in {out} were removed and every episode is scored; '
             'pass --resume to keep those that are done'] if removed else []
    failed = [EpisodeResult(episode=path, path=path, error=reason) for path, reason in unusable]
    for res in failed:
        on_result(res)
    scored: dict[str, EpisodeResult] = {}
    todo = []
    for job in jobs:
        res = reusable(out, job, key, plots=plots) if resume else None
        if res is None:
            todo.append(job)
        else:
            scored[job.episode] = res
            on_result(res)
    if resume:  # the outputs of episodes that are not in this run go
        plot_names = {_file_name(j.episode) for j in jobs}
        for p in (out / 'plots').glob('*.png'):
            if p.stem not in plot_names and p.name != 'rewards.png':
                p.unlink()
        # A reward bag lies at bags/<episode>, and an episode name may hold a folder ('x/r'): keep the top ones.
        bag_tops = {Path(j.episode).parts[0] for j in jobs} | {Path(PARTIAL_BAGS).name}
        for p in (out / 'bags').iterdir() if (out / 'bags').is_dir() else ():
            if p.name not in bag_tops:
                shutil.rmtree(p, ignore_errors=True)
    try:
        return _score_and_write(out, demo, jobs, todo, scored, failed, notes, key, ray_address=ray_address,
                                workers=workers, plots=plots, sidecar=sidecar, top_k=top_k, on_result=on_result)
    except OSError as err:
        shutil.rmtree(out / PARTIAL_BAGS, ignore_errors=True)
        msg = f'writing the outputs into {out} failed ({err.strerror or err}); {RESUME_HINT}'
        raise OutputError(msg) from None


#: What to do after a run stopped on a full disk: the records written so far are complete.
RESUME_HINT = 'free some space, then run the same command with --resume: the episodes recorded so far are kept'


def _score_and_write(out: Path, demo: Any, jobs: Sequence[RescoreJob], todo: list[RescoreJob],
                     scored: dict[str, EpisodeResult], failed: list[EpisodeResult], notes: list[str], key: str, *,
                     ray_address: str | None, workers: int, plots: bool, sidecar: bool, top_k: int | None,
                     on_result: Callable[[EpisodeResult], None]) -> RescoreRun:
    """Score ``todo`` and write every output (the rest of :func:`rescore`)."""
    errors: dict[str, EpisodeResult] = {}
    for res in run_ray(todo, ray_address) if ray_address else run_local(todo, workers):
        on_result(res)
        if res.error is not None:
            errors[res.episode] = res
            continue
        if plots:
            write_match_plot(out, res, demo.first_rgb, demo.tracks_2d[0])
        write_record(out, res, key, sidecar=sidecar)
        scored[res.episode] = res
    results = [scored[j.episode] for j in jobs if j.episode in scored]
    failed += [errors[j.episode] for j in jobs if j.episode in errors]
    write_rewards(out, results)
    ranked, ranking_notes = write_summary(out, results, top_k)
    atomic.write_text(out / 'errors.json', json.dumps([{'episode': f.episode, 'path': f.path, 'error': f.error}
                                                       for f in failed], indent=1))
    if plots and ranked:
        write_reward_curves(out, ranked)
    shutil.rmtree(out / PARTIAL_BAGS, ignore_errors=True)  # every episode's bag is in place, or was not written
    return RescoreRun(ranked, failed, notes + ranking_notes)
