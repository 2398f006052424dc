"""Datasets of recorded Meta-World episodes: per task, demos (expert) and mixed-quality rollouts.

Layout: ``OUT/<task>/demo_00``, ``OUT/<task>/rollout_000``, ... (rosbag2 MCAP bags), and
``OUT/index.json`` with every episode's summary. Episodes already on disk are kept (resumable).
Each episode is recorded in a fresh worker process (one renderer per process under OSMesa).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from p2r_ros.sim.policies import dataset_schedule
from p2r_ros.sim.recorder import EpisodeSpec

#: The tasks of a dataset unless told otherwise (the benchmark's six).
DEFAULT_TASKS = ('drawer-open-v3', 'door-open-v3', 'button-press-topdown-v3', 'window-open-v3',
                 'faucet-open-v3', 'plate-slide-v3')


#: Tier E's demo agents: a skin-like tone, and a blue unlike the rollouts' red and black Sawyer.
DEMO_AGENT_COLOURS = ([0.87, 0.68, 0.55], [0.25, 0.45, 0.85])


def plan_dataset(tasks: Sequence[str], episodes: int, out: str | Path, *, demos: int = 1, seed: int = 0,
                 camera: str = 'corner3', rollout_camera: str | None = None, size: int = 128, stride: int = 2,
                 max_steps: int = 150, depth_encoding: str = '16UC1', schedule: str = 'mixed',
                 appearance_gap: bool = False, fovy: float | None = None,
                 aim_at_object: bool = False, embodiment_gap: bool = False,
                 env: str = 'metaworld') -> list[EpisodeSpec]:
    """The specs of a dataset, deterministic in its arguments.

    ``embodiment_gap`` (tier E): the demos' agent is recoloured (:data:`DEMO_AGENT_COLOURS`, untextured), they
    carry no agent mask, and each is written as an mp4 video too; the rollouts are unchanged.
    """
    out = Path(out)
    specs = []
    for ti, task in enumerate(tasks):
        common = dict(task=task, width=size, height=size, stride=stride, max_steps=max_steps,
                      depth_encoding=depth_encoding, fovy=fovy, aim_at_object=aim_at_object, env=env)
        for d in range(demos):
            gap = dict(appearance={'agent_rgb': DEMO_AGENT_COLOURS[d % len(DEMO_AGENT_COLOURS)]}, agent_mask=False,
                       video=True) if embodiment_gap else {}
            specs.append(EpisodeSpec(out=str(out / task / f'demo_{d:02d}'), seed=seed + 10_000 * (ti + 1) + d,
                                     mode='expert', camera=camera, role='demo', **gap, **common))
        for i in range(episodes):
            ep_seed = seed + 10_000 * (ti + 1) + 100 + i
            rng = np.random.default_rng(ep_seed)
            mode, params = dataset_schedule(i, rng, max_steps, schedule)
            appearance = {}
            if appearance_gap:
                appearance = {'light_scale': float(rng.uniform(0.5, 0.8)), 'ambient': float(rng.uniform(0.1, 0.3)),
                              'object_rgb': rng.uniform(0.2, 0.9, 3).round(3).tolist(),
                              'table_rgb': rng.uniform(0.4, 1.0, 3).round(3).tolist()}
            specs.append(EpisodeSpec(out=str(out / task / f'rollout_{i:03d}'), seed=ep_seed, mode=mode,
                                     params=params, camera=rollout_camera or camera, appearance=appearance,
                                     role='rollout', **common))
    return specs


def _record(spec: dict[str, Any]) -> dict[str, Any]:
    from p2r_ros.sim.recorder import record_episode

    t = time.time()
    try:
        summary = record_episode(spec)
    except Exception as err:  # reported per episode; the dataset goes on
        return {'path': spec['out'], 'error': f'{type(err).__name__}: {err}', 'spec': spec}
    summary['seconds'] = round(time.time() - t, 2)
    return summary


def task_dirs(dataset: str | Path, tasks: Sequence[str] | None = None) -> list[Path]:
    """The task folders of a dataset (those holding a ``demo_*``), or only those named in ``tasks``; a folder
    without a demo (``bags/corner2``: rollouts of the bundled tasks from another camera) is not a task."""
    return sorted(p for p in Path(dataset).iterdir()
                  if p.is_dir() and (not tasks or p.name in tasks) and any(p.glob('demo_*')))


def read_summary(path: str | Path) -> dict[str, Any] | None:
    """The recorder's summary stored in a bag's metadata, or None."""
    from p2r_ros.io.bag import bag_custom_data

    data = bag_custom_data(path).get('p2r_sim')
    if not data:
        return None
    summary = json.loads(data)
    summary['path'] = str(path)
    return summary


def build_dataset(specs: Sequence[EpisodeSpec], out: str | Path, *, workers: int = 2,
                  log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Record every spec not yet on disk with ``workers`` processes; writes ``OUT/index.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done, todo = [], []
    for spec in specs:
        p = Path(spec.out)
        summary = read_summary(p) if (p / 'metadata.yaml').is_file() else None
        if summary is not None:
            done.append(summary)
        else:
            if p.exists():
                import shutil

                shutil.rmtree(p)  # an interrupted recording
            p.parent.mkdir(parents=True, exist_ok=True)
            todo.append(asdict(spec))
    log(f'{len(done)} episodes already recorded, {len(todo)} to record with {workers} worker(s)')
    t0 = time.time()
    results = list(done)
    if todo:
        ctx = mp.get_context('spawn')
        with ctx.Pool(max(1, workers), maxtasksperchild=1) as pool:
            for i, res in enumerate(pool.imap_unordered(_record, todo), start=1):
                results.append(res)
                status = res.get('error') or f"success={res['success']} return={res['env_return']:.3f}"
                log(f'[{i}/{len(todo)}] {res["path"]}: {status}')
    results.sort(key=lambda r: r['path'])
    index = {'episodes': results, 'generation_seconds': round(time.time() - t0, 1)}
    (out / 'index.json').write_text(json.dumps(index, indent=1))
    return results
