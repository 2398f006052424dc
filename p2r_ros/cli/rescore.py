"""``p2r-rescore``: score recorded rosbag2 episodes against one demo, rank them, keep the top k.

    p2r-rescore --demo demo.npz --out results/ episodes/ --top-k 10 --workers 2 --write-bags

DEMO is a prepared ``.npz``, a bag or a video; each EPISODE is a bag or a folder of bags.
Writes ``rewards.csv`` (episode,step,stamp_ns,reward), ``summary.csv``
(episode,path,frames,return,rank[,sim_return,sim_success]), ``top_k.txt``, ``plots/`` and, with
``--write-bags``, each episode with ``/p2r/reward`` and ``/p2r/episode_return`` added (or a
sidecar bag holding only those, with ``--sidecar``). Rewards are exactly the live node's for the
same frames: both run :class:`p2r_ros.core.EpisodeScorer`.
"""

from __future__ import annotations

import argparse
import csv
import functools
import itertools
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from p2r_ros.cli.common import add_config_flags, add_topic_flags, cli_errors, configs_from, topics_from
from p2r_ros.config import config_to_dict, scorer_config
from p2r_ros.errors import P2RError

REWARDS_HEADER = ['episode', 'step', 'stamp_ns', 'reward']
SUMMARY_HEADER = ['episode', 'path', 'frames', 'return', 'rank']
SIM_TOPICS = ('/sim/reward', '/sim/success')  # the sim recorder's engineered reward and success flag


def episode_names(bags: list[Path]) -> list[str]:
    """Short unique names: paths relative to the bags' common folder."""
    if len(bags) == 1:
        return [bags[0].name]
    root = Path(os.path.commonpath([str(b.resolve()) for b in bags]))
    return [str(b.resolve().relative_to(root)) for b in bags]


#: Frames decoded before they are scored, a chunk at a time: scoring runs faster on a warm cache than
#: interleaved with decoding (the rewards are the same).
READ_CHUNK_FRAMES = 16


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


def score_episode(job: dict[str, Any]) -> dict[str, Any]:
    """Score one bag (runs in a worker process or a Ray task). Never raises for bad input."""
    from p2r_ros.core import cvthreads
    from p2r_ros.core.episode import EpisodeScorer
    from p2r_ros.io.bag import BagFrameReader, BagTopics, write_reward_bag

    cvthreads.single_threaded()  # in whichever process runs it: this one, a pool worker, a Ray worker
    t0 = time.monotonic()
    out: dict[str, Any] = {'episode': job['episode'], 'path': job['path'], 'problems': []}
    try:
        cfg = scorer_config(job['config'])
        demo = _load_demo(job['demo'])
        scorer = EpisodeScorer(demo, cfg)
        rewards, stamps = [], []
        first_rgb = None
        with BagFrameReader(job['path'], BagTopics(**job['topics']), tolerance_s=job['tolerance_s'],
                            scalar_topics=SIM_TOPICS) as reader:
            try:
                for frame in _in_chunks(reader.frames(), READ_CHUNK_FRAMES):
                    if first_rgb is None:
                        first_rgb = frame.rgb
                        start = scorer.start(frame)
                        r = start.reward
                        out['matched_points'] = start.matched_points.tolist()
                        out['inliers'] = start.alignment.inliers.tolist()
                    else:
                        r = scorer.step(frame)
                    rewards.append(r)
                    stamps.append(frame.stamp_ns)
            finally:
                out['problems'] = reader.problems
        if first_rgb is None:
            raise P2RError(f'bag {job["path"]} has no frames on {job["topics"]["color"]}')
        record = scorer.end()
        out.update(frames=len(rewards), rewards=rewards, stamps=stamps, episode_return=record.episode_return,
                   dims=record.dims, points=record.num_points, first_rgb=first_rgb)
        sim = reader.scalars
        sim_r, sim_s = sim['/sim/reward'], sim['/sim/success']
        if sim_r:
            out['sim_return'] = float(np.mean([v for _, v in sim_r]))
        if sim_s:
            out['sim_success'] = bool(sim_s[-1][1])
        if job.get('write_bags'):
            dest = Path(job['write_bags']) / job['episode']
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists():
                import shutil

                shutil.rmtree(dest)
            write_reward_bag(job['path'], dest, list(zip(stamps, rewards)), record.episode_return,
                             copy=not job.get('sidecar'))
            out['reward_bag'] = str(dest)
    except P2RError as err:
        out['error'] = str(err)
    out['seconds'] = time.monotonic() - t0
    return out


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` fresh (spawned) processes for :func:`score_episode`."""
    import multiprocessing as mp

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context('spawn'), initializer=_init_worker)


def _init_worker() -> None:
    """Load the compiled kernels before the worker's first episode."""
    from p2r_ros.core import kernels

    kernels.warm_up()


def run_local(jobs: list[dict[str, Any]], workers: int, *,
              pool: ProcessPoolExecutor | None = None) -> Iterable[dict[str, Any]]:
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


def run_ray(jobs: list[dict[str, Any]], address: str) -> Iterable[dict[str, Any]]:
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


class Progress:
    """A progress bar on a terminal, plain log lines otherwise."""

    def __init__(self, total: int, stream: Any = sys.stderr) -> None:
        self.total, self.done, self.frames = total, 0, 0
        self.stream = stream
        self.bar = None
        if stream.isatty():
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, unit='episode', file=stream, dynamic_ncols=True)
            except ImportError:
                self.bar = None

    def update(self, result: dict[str, Any]) -> None:
        self.done += 1
        self.frames += int(result.get('frames', 0))
        status = f"error: {result['error']}" if 'error' in result else f"return {result['episode_return']:.6f}"
        if self.bar is not None:
            self.bar.set_postfix(frames=self.frames)
            self.bar.update(1)
        else:
            print(f'[{self.done}/{self.total}] {result["episode"]}: {result.get("frames", 0)} frames, {status}',
                  file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def write_summary(out: Path, results: list[dict[str, Any]], top_k: int | None) -> list[dict[str, Any]]:
    """summary.csv (ranked, best first) and top_k.txt from the scored episodes."""
    good = sorted((r for r in results if 'error' not in r), key=lambda r: (-r['episode_return'], r['episode']))
    has_sim = any('sim_return' in r for r in good)
    header = SUMMARY_HEADER + (['sim_return', 'sim_success'] if has_sim else [])
    with (out / 'summary.csv').open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for rank, r in enumerate(good, start=1):
            r['rank'] = rank
            row = [r['episode'], r['path'], r['frames'], repr(float(r['episode_return'])), rank]
            if has_sim:
                row += [repr(r.get('sim_return', '')), r.get('sim_success', '')]
            w.writerow(row)
    if top_k is not None:
        (out / 'top_k.txt').write_text(''.join(f'{r["path"]}\n' for r in good[:top_k]))
    return good


def write_plots(out: Path, ranked: list[dict[str, Any]], demo_rgb: np.ndarray, demo_points: np.ndarray) -> None:
    import cv2
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    plots = out / 'plots'
    plots.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    known = any('sim_success' in r for r in ranked)
    cmap = plt.get_cmap('viridis')
    for r in ranked:
        t = np.linspace(0, 1, len(r['rewards']))
        if known:
            color = 'tab:green' if r.get('sim_success') else 'tab:red'
        else:
            color = cmap(1 - (r['rank'] - 1) / max(1, len(ranked) - 1))
        ax.plot(t, r['rewards'], color=color, alpha=0.8, lw=1.2)
    ax.set_xlabel('normalized time')
    ax.set_ylabel('P2R reward (-goal distance; m for 3-D, px for 2-D)')
    ax.set_title('reward curves' + (' (green: success, red: failure)' if known else ' (yellow: best rank)'))
    fig.tight_layout()
    fig.savefig(plots / 'rewards.png', dpi=110)
    plt.close(fig)
    for r in ranked:
        if 'first_rgb' not in r:
            continue
        img = match_figure(demo_rgb, demo_points, np.asarray(r['first_rgb'], np.uint8),
                           np.asarray(r['matched_points'], np.float32), np.asarray(r['inliers'], bool))
        name = r['episode'].replace(os.sep, '__')
        cv2.imwrite(str(plots / f'{name}.png'), img[..., ::-1])


def match_figure(demo_rgb: np.ndarray, demo_pts: np.ndarray, roll_rgb: np.ndarray, roll_pts: np.ndarray,
                 inliers: np.ndarray, height: int = 384) -> np.ndarray:
    """Demo and rollout first frames side by side, matched points joined by lines (RGB)."""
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


def rescore(demo_path: str, episodes: list[str], out: Path, *, cfg: Any, ncfg: Any, topics: Any,
            workers: int = 1, ray_address: str | None = None, top_k: int | None = None,
            write_bags: bool = False, sidecar: bool = False, plots: bool = True,
            log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> tuple[list[dict], list[dict]]:
    """Score ``episodes`` against the demo; returns (ranked results, failed results)."""
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.bag import find_bags
    from p2r_ros.io.demo_source import load_demo

    out.mkdir(parents=True, exist_ok=True)
    demo = load_demo(demo_path, cfg, topics, tolerance_s=ncfg.sync_tolerance_s)
    prepared = save_demo(demo, out / 'demo.npz')
    bags = find_bags(episodes)
    names = episode_names(bags)
    common = {'demo': str(prepared), 'config': config_to_dict(cfg), 'topics': topics.__dict__,
              'tolerance_s': ncfg.sync_tolerance_s,
              'write_bags': str(out / 'bags') if write_bags else None, 'sidecar': sidecar}
    jobs = [{**common, 'episode': n, 'path': str(b)} for n, b in zip(names, bags)]
    results: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    progress = Progress(len(jobs))
    with (out / 'rewards.csv').open('w', newline='') as fh:
        writer = csv.writer(fh)
        writer.writerow(REWARDS_HEADER)
        fh.flush()
        stream = run_ray(jobs, ray_address) if ray_address else run_local(jobs, workers)
        try:
            for res in stream:
                progress.update(res)
                for p in res.get('problems', []):
                    log(f'p2r-rescore: warning: {p}')
                if 'error' in res:
                    failed.append(res)
                    log(f'p2r-rescore: {res["path"]}: {res["error"]}; skipped')
                    continue
                for step, (stamp, r) in enumerate(zip(res['stamps'], res['rewards'])):
                    writer.writerow([res['episode'], step, stamp, repr(float(r))])
                fh.flush()
                results.append(res)
        finally:
            progress.close()
            ranked = write_summary(out, results, top_k)
            (out / 'errors.json').write_text(json.dumps([{k: f[k] for k in ('episode', 'path', 'error')}
                                                         for f in failed], indent=1))
    if plots and ranked:
        write_plots(out, ranked, demo.first_rgb, demo.tracks_2d[0])
    return ranked, failed


@cli_errors('p2r-rescore')
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='p2r-rescore', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('episodes', nargs='+', help='rosbag2 bags, or folders holding bags')
    parser.add_argument('--demo', required=True, help='prepared .npz, demo bag or video')
    parser.add_argument('--out', required=True, help='output folder')
    parser.add_argument('--top-k', type=int, help='write top_k.txt with the K best episodes')
    parser.add_argument('--workers', type=int, default=1, help='local worker processes (default 1)')
    parser.add_argument('--ray', metavar='auto|ADDRESS|local', help='spread episodes over a Ray cluster')
    parser.add_argument('--write-bags', action='store_true', help='write each episode with reward topics added')
    parser.add_argument('--sidecar', action='store_true', help='with --write-bags: reward topics only')
    parser.add_argument('--no-plots', action='store_true')
    parser.add_argument('--keep-going', action='store_true', help='exit 0 even when some episodes failed')
    add_topic_flags(parser)
    add_config_flags(parser)
    args = parser.parse_args(argv)
    cfg, ncfg = configs_from(args)
    ranked, failed = rescore(args.demo, args.episodes, Path(args.out), cfg=cfg, ncfg=ncfg,
                             topics=topics_from(args), workers=args.workers, ray_address=args.ray,
                             top_k=args.top_k, write_bags=args.write_bags, sidecar=args.sidecar,
                             plots=not args.no_plots)
    print(f'p2r-rescore: scored {len(ranked)} episode(s), {len(failed)} failed; results in {args.out}')
    for r in ranked[: min(5, len(ranked))]:
        print(f'  #{r["rank"]} {r["episode"]}: return {r["episode_return"]:.6f}')
    if failed and not args.keep_going:
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
