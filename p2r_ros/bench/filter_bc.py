"""Filtered behaviour cloning (``p2r-bench filter-bc``): what a reward's ranking is for (paper §5.3, Fig. 9).

Per task: a mixed-quality dataset (``p2r-sim``'s ``mixed`` schedule: experts, noisy experts, experts that stop
short or aim off, the opposite task's expert, random actions; about a third succeed), recorded with each step's
action and low-dimensional observation (``/sim/action``, ``/sim/observation``). Each method scores every
episode against the task's demo; its top k episodes train a behaviour-cloning policy, an MLP from the
observation to the action, with one recipe and one seed for all (:class:`Recipe`); the policy runs in the
simulator on seeds that no recorded episode has (``EVAL_SEED0`` on), and its success rate is reported with a
Wilson 95 % interval, beside the share of successes in its top k (the selection's precision).

The policy sees the state, not the images: the test is the choice of data, not the policy's vision, and it
stays on the CPU. Methods that choose the same episodes share one policy (training is deterministic).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from p2r_ros.errors import P2RError

#: The methods compared: P2R (by default with the object tracker, and with Lucas-Kanade alone: ``p2r_lk``), the
#: baselines of the quality bench, the simulator's own reward, and a random choice.
DEFAULT_METHODS = ('p2r', 'p2r_lk', 'pixel_mse', 'hudor_plus', 'oracle', 'env', 'random')
KS = (10, 20, 40)
#: Evaluation seeds start here: the recorder's dataset seeds are 10 000 * (task index + 1) + 100 + i.
EVAL_SEED0 = 900_000


@dataclass(frozen=True)
class Recipe:
    """The one behaviour-cloning recipe: an MLP (``hidden`` x ``layers``, ReLU, tanh out) on the observation
    standardized by its training data, mean squared error on the action, Adam, ``steps`` batches."""

    hidden: int = 256
    layers: int = 2
    steps: int = 2000
    batch: int = 256
    lr: float = 1e-3
    seed: int = 0


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95 % by default)."""
    if n == 0:
        return float('nan'), float('nan')
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def record(task: str, out: Path, episodes: int, workers: int, log: Callable[[str], None]) -> Path:
    """The task's dataset under ``out`` (one expert demo and ``episodes`` rollouts; what exists is kept)."""
    from p2r_ros.sim.dataset import build_dataset, plan_dataset

    specs = plan_dataset([task], episodes, out, demos=1)
    results = build_dataset(specs, out, workers=workers, log=log)
    failed = [r for r in results if 'error' in r]
    if failed:
        log(f'{task}: {len(failed)} of {len(specs)} episodes could not be recorded (first: {failed[0]["error"]}); '
            'they are left out')
    return out / task


def bc_pairs(bags: Sequence[Path]) -> tuple[np.ndarray, np.ndarray]:
    """Every step's ``(observation, action)`` of the episodes ``bags``, stacked."""
    from p2r_ros.io.bag import read_arrays
    from p2r_ros.sim.recorder import ACTION_TOPIC, OBSERVATION_TOPIC

    obs, act = [], []
    for bag in bags:
        _, a = read_arrays(bag, ACTION_TOPIC)
        _, o = read_arrays(bag, OBSERVATION_TOPIC)
        if len(a) == 0 or len(o) < len(a):
            msg = f'bag {bag} has no {ACTION_TOPIC} / {OBSERVATION_TOPIC}; record it again with p2r-sim dataset'
            raise P2RError(msg)
        obs.append(o[:len(a)])
        act.append(a)
    return np.concatenate(obs), np.concatenate(act)


def train_policy(obs: np.ndarray, act: np.ndarray, recipe: Recipe) -> Callable[[np.ndarray], np.ndarray]:
    """A behaviour-cloning policy (observation -> action) trained on the pairs, deterministic in ``recipe.seed``."""
    import torch

    torch.manual_seed(recipe.seed)
    mean, std = obs.mean(axis=0), obs.std(axis=0) + 1e-6
    dims = [obs.shape[1]] + [recipe.hidden] * recipe.layers
    layers: list[Any] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
    net = torch.nn.Sequential(*layers, torch.nn.Linear(dims[-1], act.shape[1]), torch.nn.Tanh())
    x = torch.from_numpy(((obs - mean) / std).astype(np.float32))
    y = torch.from_numpy(np.clip(act, -1, 1).astype(np.float32))
    opt = torch.optim.Adam(net.parameters(), lr=recipe.lr)
    gen = torch.Generator().manual_seed(recipe.seed)
    for _ in range(recipe.steps):
        idx = torch.randint(0, len(x), (min(recipe.batch, len(x)),), generator=gen)
        loss = torch.nn.functional.mse_loss(net(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()

    def policy(o: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            z = torch.from_numpy(((np.asarray(o, np.float64) - mean) / std).astype(np.float32))[None]
            return net(z)[0].numpy()

    return policy


def rollout_success(policy: Callable[[np.ndarray], np.ndarray], env: Any, seed: int, max_steps: int) -> bool:
    """Whether ``policy`` succeeds at any step of the episode of ``seed`` (Meta-World's success) in ``env``
    (:func:`p2r_ros.sim.recorder._make_env`'s)."""
    from p2r_ros.sim.recorder import seed_env

    seed_env(env, seed)
    obs, _ = env.reset()
    for _ in range(max_steps):
        obs, _, _, truncated, info = env.step(np.clip(policy(obs), -1, 1))
        if info.get('success'):
            return True
        if truncated:
            break
    return False


def _job(task_dir: str, bags: list[str], task: str, seeds: list[int], max_steps: int,
         recipe: dict[str, Any]) -> dict[str, Any]:
    """Train on ``bags`` and evaluate on ``seeds`` (one worker's unit)."""
    import torch

    torch.set_num_threads(1)
    t0 = time.monotonic()
    obs, act = bc_pairs([Path(b) for b in bags])
    policy = train_policy(obs, act, Recipe(**recipe))
    t_train = time.monotonic() - t0
    from p2r_ros.sim.recorder import _make_env

    env = _make_env(task, seeds[0])
    try:
        wins = [rollout_success(policy, env, s, max_steps) for s in seeds]
    finally:
        env.close()
    return {'successes': int(sum(wins)), 'episodes': len(seeds), 'pairs': len(obs),
            'train_seconds': t_train, 'eval_seconds': time.monotonic() - t0 - t_train}


def episode_scores(task_dir: Path, methods: Sequence[str], *, seed: int = 0,
                   log: Callable[[str], None] = print) -> tuple[list[Any], dict[str, np.ndarray]]:
    """The rollouts and each method's return for each (``random``: a seeded random score); NaN where a method
    could not score one."""
    from p2r_ros.bench.quality import load_episode, method_curves
    from p2r_ros.core.reward import episode_return

    complete = sorted(p for p in task_dir.glob('rollout_*') if (p / 'metadata.yaml').is_file())
    demos = sorted(p for p in task_dir.glob('demo_*') if (p / 'metadata.yaml').is_file())
    if not demos or not complete:
        msg = f'{task_dir} has no recorded demo or rollouts'
        raise P2RError(msg)
    demo = load_episode(demos[0])
    rollouts = [load_episode(p) for p in complete]
    scores: dict[str, np.ndarray] = {}
    for m in methods:
        t0 = time.monotonic()
        if m == 'random':
            scores[m] = np.random.default_rng(seed).random(len(rollouts))
            continue
        errors: list[str] = []
        curves = method_curves(m, task_dir, demo, rollouts, errors)
        scores[m] = np.array([episode_return(c) if np.isfinite(c).any() else np.nan for c in curves])
        log(f'{task_dir.name}: {m} scored {len(rollouts)} episodes in {time.monotonic() - t0:.0f} s'
            + (f' ({len(errors)} could not be scored; first: {errors[0]})' if errors else ''))
    return rollouts, scores


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` highest scores (NaN last; ties in index order)."""
    s = np.where(np.isfinite(scores), scores, -np.inf)
    return np.argsort(-s, kind='stable')[:k]


def run_task(task: str, data: Path, *, episodes: int = 100, ks: Sequence[int] = KS,
             methods: Sequence[str] = DEFAULT_METHODS, eval_episodes: int = 50, max_steps: int = 150,
             workers: int = 2, recipe: Recipe = Recipe(), log: Callable[[str], None] = print) -> dict[str, Any]:
    """The whole protocol on one task; what the dataset already holds is not recorded again."""
    from p2r_ros.core import kernels
    from p2r_ros.rescore import worker_pool

    kernels.offline_process()
    t0 = time.monotonic()
    task_dir = record(task, data, episodes, workers, log)
    t_record = time.monotonic() - t0
    rollouts, scores = episode_scores(task_dir, methods, log=log)
    t_score = time.monotonic() - t0 - t_record
    success = np.array([r.success for r in rollouts])
    seeds = [EVAL_SEED0 + i for i in range(eval_episodes)]
    choices = {(m, k): top_k(scores[m], k) for m in methods for k in ks if k <= len(rollouts)}
    unique: dict[tuple[int, ...], list[tuple[str, int]]] = {}
    for key, idx in choices.items():
        unique.setdefault(tuple(sorted(int(i) for i in idx)), []).append(key)
    results: dict[tuple[int, ...], dict[str, Any]] = {}
    with worker_pool(workers) as pool:
        futures = {pool.submit(_job, str(task_dir), [str(task_dir / rollouts[i].name) for i in chosen], task, seeds,
                               max_steps, asdict(recipe)): chosen for chosen in unique}
        for f in as_completed(futures):
            results[futures[f]] = f.result()
            log(f'{task}: a policy for {", ".join(f"{m}@{k}" for m, k in unique[futures[f]])}: '
                f'{results[futures[f]]["successes"]}/{eval_episodes}')
    table: dict[str, dict[str, Any]] = {m: {} for m in methods}
    for (m, k), idx in choices.items():
        r = results[tuple(sorted(int(i) for i in idx))]
        lo, hi = wilson(r['successes'], r['episodes'])
        table[m][str(k)] = {'success_rate': r['successes'] / r['episodes'], 'ci95': [lo, hi],
                            'precision': float(success[idx].mean()), 'episodes_chosen': [rollouts[i].name for i in idx],
                            'pairs': r['pairs']}
    return {'task': task, 'episodes': len(rollouts), 'successes': int(success.sum()), 'ks': list(ks),
            'eval_episodes': eval_episodes, 'eval_seeds': [seeds[0], seeds[-1]], 'max_steps': max_steps,
            'recipe': asdict(recipe), 'policies_trained': len(unique), 'methods': table,
            'seconds': {'record': t_record, 'score': t_score, 'bc': time.monotonic() - t0 - t_record - t_score,
                        'total': time.monotonic() - t0}}


#: What two runs of one task must agree on for their methods to share a table: the same dataset and evaluation.
SAME_RUN_KEYS = ('episodes', 'successes', 'eval_episodes', 'eval_seeds', 'max_steps', 'recipe')


def merge_tasks(tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per task from the entries of several runs (``--from-json``): a task run twice, with other
    methods on the same dataset and evaluation, gets the methods of both (a method in both: the later run's).
    Runs of one task that disagree on :data:`SAME_RUN_KEYS` are refused, since their figures do not compare."""
    out: dict[str, dict[str, Any]] = {}
    for t in tasks:
        name = t['task']
        if name not in out:
            out[name] = {**t, 'methods': dict(t['methods']), 'seconds': dict(t['seconds'])}
            continue
        first = out[name]
        differ = [k for k in SAME_RUN_KEYS if first.get(k) != t.get(k)]
        if differ:
            msg = (f'filter-bc: two runs of {name} differ in {", ".join(differ)} '
                   f'({", ".join(f"{first.get(k)} against {t.get(k)}" for k in differ)}), so their methods do not '
                   'share a table; pass the JSON files of one dataset and one evaluation')
            raise P2RError(msg)
        first['methods'].update(t['methods'])
        first['policies_trained'] = first.get('policies_trained', 0) + t.get('policies_trained', 0)
        first['seconds'] = {k: first['seconds'].get(k, 0.0) + v for k, v in t['seconds'].items()}
    return list(out.values())


def mean_table(tasks: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per method and k, the mean over tasks of the success rate and the precision."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for m in tasks[0]['methods']:
        out[m] = {}
        for k in tasks[0]['methods'][m]:
            cells = [t['methods'][m][k] for t in tasks if k in t['methods'].get(m, {})]
            out[m][k] = {'success_rate': float(np.mean([c['success_rate'] for c in cells])),
                         'precision': float(np.mean([c['precision'] for c in cells]))}
    return out


def markdown(res: dict[str, Any]) -> str:
    """The tables: per task and the mean, success rate (95 % interval) and precision for each k."""
    lines: list[str] = []
    for t in res['tasks']:
        ks = list(next(iter(t['methods'].values())))
        lines += [f'### {t["task"]} ({t["episodes"]} episodes, {t["successes"]} successes; each policy evaluated on '
                  f'{t["eval_episodes"]} unseen seeds)', '',
                  '| method | ' + ' | '.join(f'k={k}: success (95 % CI) / precision' for k in ks) + ' |',
                  '|---|' + '---|' * len(ks)]
        for m, row in t['methods'].items():
            cells = [f'{c["success_rate"]:.2f} ({c["ci95"][0]:.2f}-{c["ci95"][1]:.2f}) / {c["precision"]:.2f}'
                     for c in (row[k] for k in ks)]
            lines.append(f'| {m} | ' + ' | '.join(cells) + ' |')
        s = t['seconds']
        lines += ['', f'Time: {s["total"] / 60:.1f} min (recording {s["record"] / 60:.1f}, scoring '
                  f'{s["score"] / 60:.1f}, behaviour cloning {s["bc"] / 60:.1f}; {t["policies_trained"]} policies).', '']
    if len(res['tasks']) > 1:
        mean = mean_table(res['tasks'])
        ks = list(next(iter(mean.values())))
        lines += ['### Mean over the tasks', '', '| method | ' + ' | '.join(f'k={k}: success / precision' for k in ks)
                  + ' |', '|---|' + '---|' * len(ks)]
        for m, row in mean.items():
            lines.append(f'| {m} | ' + ' | '.join(f'{row[k]["success_rate"]:.2f} / {row[k]["precision"]:.2f}'
                                                  for k in ks) + ' |')
    return '\n'.join(lines) + '\n'


def plot(res: dict[str, Any], path: Path) -> Path:
    """Success rate against k per method (the paper's Fig. 9), one panel per task and the mean."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    panels = [(t['task'], {m: {k: c['success_rate'] for k, c in row.items()} for m, row in t['methods'].items()})
              for t in res['tasks']]
    if len(res['tasks']) > 1:
        panels.append(('mean', {m: {k: c['success_rate'] for k, c in row.items()}
                                for m, row in mean_table(res['tasks']).items()}))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (name, rows) in zip(axes[0], panels):
        for i, (m, row) in enumerate(rows.items()):
            ks = sorted(row, key=int)
            ax.plot([int(k) for k in ks], [row[k] for k in ks], marker='o', color=f'C{i}', label=m,
                    lw=2.2 if m == 'p2r' else 1.2, ls='--' if m in ('oracle', 'env', 'random') else '-')
        ax.set_title(name)
        ax.set_xlabel('top k episodes')
        ax.set_ylim(-0.02, 1.02)
    axes[0][0].set_ylabel('BC policy success rate')
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
