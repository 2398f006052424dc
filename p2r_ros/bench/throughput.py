"""Offline rescoring throughput against the decode-only floor, measured in one run on the same bags."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.config import config_to_dict, scorer_config
from p2r_ros.errors import InputError
from p2r_ros.rescore import RescoreJob, run_local, worker_pool


def decode_only(bags: list[Path]) -> tuple[int, float]:
    """Read and decode every frame of ``bags`` (colour, depth, mask): ``(frames, seconds)``."""
    from p2r_ros.io.bag import BagFrameReader

    t0 = time.perf_counter()
    n = 0
    for b in bags:
        with BagFrameReader(b) as r:
            for _ in r.frames():
                n += 1
    return n, time.perf_counter() - t0


def _decode_bag(path: str) -> int:
    return decode_only([Path(path)])[0]


def decode_parallel(bags: list[Path], workers: int) -> tuple[int, float]:
    """The floor on ``workers`` processes (one bag a task, as rescoring submits them): what this machine
    gives two processes doing the same work, the reference for rescoring's scaling."""
    with worker_pool(workers) as pool:
        list(pool.map(_warm_worker, range(workers)))
        t0 = time.perf_counter()
        n = sum(pool.map(_decode_bag, [str(b) for b in bags]))
        return n, time.perf_counter() - t0


_WARM_S = 0.5  # how long each warm-up task keeps its worker busy (left out of the start-up figure)


def _warm_worker(_: int) -> None:
    """Import what a rescoring worker needs and stay busy briefly, so that every worker starts."""
    import p2r_ros.core.episode  # noqa: F401
    import p2r_ros.io.bag  # noqa: F401
    import p2r_ros.rescore  # noqa: F401

    time.sleep(_WARM_S)


def rescoring(bags: list[Path], demo_npz: Path, workers: int, config: Any = None) -> tuple[int, float, float]:
    """Score every bag against the demo with ``workers`` processes: ``(frames, seconds, start_s)``.

    With ``workers`` > 1 the pool is started and warmed first; ``start_s`` is that start-up (spawning
    and importing), paid once per run, and ``seconds`` the scoring after it.
    """
    config = scorer_config() if config is None else config
    jobs = [RescoreJob(episode=b.name, path=str(b), demo=str(demo_npz), config=config) for b in bags]
    if workers <= 1:
        from p2r_ros.core import kernels

        kernels.use_compiled()  # as each pool worker does when it starts
        t0 = time.perf_counter()
        n = sum(r.frames for r in run_local(jobs, 1))
        return n, time.perf_counter() - t0, 0.0
    with worker_pool(workers) as pool:
        t0 = time.perf_counter()
        list(pool.map(_warm_worker, range(workers)))
        start_s = time.perf_counter() - t0 - _WARM_S
        t0 = time.perf_counter()
        n = sum(r.frames for r in run_local(jobs, workers, pool=pool))
        return n, time.perf_counter() - t0, start_s


def run(data: Path, out_dir: Path, *, max_bags: int = 24, repeats: int = 3, config: Any = None,
        task: str | None = None) -> dict[str, Any]:
    """Floor (on 1 and 2 processes), rescoring on 1 and 2 workers, on up to ``max_bags`` rollouts of one task of
    ``data``: ``task`` (a folder name), or the first (``config``: the ScorerConfig to rescore with; the defaults
    when None).

    Each repeat measures all four in turn, and its ratios compare figures measured minutes apart at most; every
    repeat is reported (``runs``), with the median of each figure over the repeats.
    """
    from p2r_ros.core.demo import save_demo
    from p2r_ros.io.demo_source import load_demo

    config = scorer_config() if config is None else config
    tasks = sorted(p for p in data.iterdir() if p.is_dir()) if data.is_dir() else []
    if task is not None:
        tasks = [p for p in tasks if p.name == task]
    if not tasks:
        raise InputError(f'no task folder {task + " " if task else ""}under {data}; record one with p2r-sim dataset, '
                         'or pass --data and --task of one that exists')
    folder = tasks[0]
    bags = sorted(folder.glob('rollout_*'))[:max_bags]
    out_dir.mkdir(parents=True, exist_ok=True)
    demo_npz = save_demo(load_demo(folder / 'demo_00', config), out_dir / 'throughput_demo.npz')
    runs: list[dict[str, float]] = []
    frames = 0
    for _ in range(repeats):
        run_ = {}
        for name, fn in (('decode_only', lambda: (*decode_only(bags), 0.0)),
                         ('decode_only_2_workers', lambda: (*decode_parallel(bags, 2), 0.0)),
                         ('rescore_1_worker', lambda: rescoring(bags, demo_npz, 1, config)),
                         ('rescore_2_workers', lambda: rescoring(bags, demo_npz, 2, config))):
            n, s, start_s = fn()
            frames = n
            run_[f'{name}_fps'] = n / s
            if name == 'rescore_2_workers':
                run_['pool_start_s'] = start_s
        run_['ratio_1_worker_to_floor'] = run_['rescore_1_worker_fps'] / run_['decode_only_fps']
        run_['scaling_2_workers'] = run_['rescore_2_workers_fps'] / run_['rescore_1_worker_fps']
        run_['floor_scaling_2_workers'] = run_['decode_only_2_workers_fps'] / run_['decode_only_fps']
        runs.append(run_)
    median = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    return {'task': folder.name, 'bags': len(bags), 'frames': frames, 'repeats': repeats, 'runs': runs,
            'median': median, 'config': config_to_dict(config)}
