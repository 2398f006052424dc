"""Writing the reward-quality results as Markdown tables and plots (docs/benchmarks.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.bench.quality import METHODS, gap_curves, summarize

PAPER_TABLE1 = {  # Average precision, Meta-World with a robot demo (paper Table 1)
    'P2R': 0.78, 'HuDOR': 0.79, 'ROT': 0.67, 'R3M': 0.48, 'VIP': 0.72, 'GVL': 0.36,
}
TIER_NAMES = {'A': 'tier A (same camera)', 'B': 'tier B (viewpoint gap)', 'C': 'tier C (appearance gap)',
              'E': 'tier E (embodiment gap: demos by a recoloured agent, without masks; also as mp4)',
              'D': 'tier D (camera aimed at the task object, 256 px)',
              'K': 'tier K (Franka Kitchen, measured, not tuned on)'}
PAPER_TABLE1_FRANKA = {  # Average precision, Franka Kitchen with a robot demo (paper Table 1)
    'P2R': 0.94, 'HuDOR': 0.58, 'ROT': 0.88, 'R3M': 0.62, 'VIP': 0.96, 'GVL': 0.37,
}


def _f(x: float) -> str:
    return '-' if x is None or (isinstance(x, float) and math.isnan(x)) else f'{x:.2f}'


def method_table(tier: dict[str, Any]) -> list[str]:
    s = summarize(tier)
    lines = ['| method | AP | Spearman episode | Spearman step | AP hard | Spearman ep. hard | Spearman step hard |',
             '|---|---|---|---|---|---|---|']
    for m in tier['methods']:
        a, h = s[m]['all'], s[m]['hard']
        lines.append(f'| {m} | {_f(a["ap"])} | {_f(a["spearman_episode"])} | {_f(a["spearman_step"])} | '
                     f'{_f(h["ap"])} | {_f(h["spearman_episode"])} | {_f(h["spearman_step"])} |')
    return lines


def task_table(tier: dict[str, Any], methods: tuple[str, ...]) -> list[str]:
    head = '| task | rollouts (success / hard) | ' + ' | '.join(f'{m} AP / ρ ep / ρ step' for m in methods) + ' |'
    lines = [head, '|' + '---|' * (len(methods) + 2)]
    for t in tier['tasks']:
        cells = []
        for m in methods:
            v = t['methods'].get(m, {}).get('all')
            cells.append('-' if not v else f'{_f(v["ap"])} / {_f(v["spearman_episode"])} / {_f(v["spearman_step"])}')
        lines.append(f'| {t["task"]} | {t["rollouts"]} ({t["successes"]} / {t["hard"]}) | ' + ' | '.join(cells) + ' |')
    return lines


def gap_plot(tiers: dict[str, dict[str, Any]], path: Path, methods: tuple[str, ...]) -> Path:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tiers), figsize=(5 * len(tiers), 3.8), squeeze=False)
    for ax, (key, tier) in zip(axes[0], tiers.items()):
        curves = gap_curves(tier)
        for k, m in enumerate(methods):
            if m in curves:
                ax.plot(np.linspace(0, 1, len(curves[m])), curves[m], label=m, color=f'C{k}',
                        lw=2.2 if m == 'p2r' else 1.2, ls='--' if m in ('oracle', 'env') else '-')
        ax.legend(fontsize=7, loc='upper left')
        ax.axhline(0, color='k', lw=0.5)
        ax.set_title(TIER_NAMES.get(key, key))
        ax.set_xlabel('normalized time')
    axes[0][0].set_ylabel('success - failure reward (in reward std)')
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _shown(path: str) -> str:
    """``path`` relative to the working directory where it lies below it (as a user would type it)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def merge_results(files: list[tuple[str, dict[str, Any]]]) -> tuple[dict[str, dict[str, Any]], dict[str, list[str]]]:
    """``p2r-bench quality --json`` results of several runs, ``(name, results)`` in order, as one: a tier in more
    than one run takes each method from the last run that has it (per task). Returns the tiers and, per tier,
    a line per run naming the methods it gave."""
    tiers: dict[str, dict[str, Any]] = {}
    sources: dict[str, list[str]] = {}
    for name, results in files:
        for key, tier in results.items():
            methods = sorted({m for t in tier['tasks'] for m in t['methods']})
            sources.setdefault(key, []).append(f'`{name}`: {", ".join(methods)}')
            if key not in tiers:
                tiers[key] = json.loads(json.dumps(tier))
                continue
            have = {t['task']: t for t in tiers[key]['tasks']}
            for t in tier['tasks']:
                if t['task'] in have:
                    have[t['task']]['methods'].update(t['methods'])
                    have[t['task']]['errors'] = have[t['task']]['errors'] + t['errors']
                else:
                    tiers[key]['tasks'].append(t)
            tiers[key]['evaluation_seconds'] = tiers[key]['evaluation_seconds'] + tier['evaluation_seconds']
            tiers[key]['methods'] = list(dict.fromkeys(list(tiers[key].get('methods', [])) + list(tier.get('methods', []))))
    return {k: tiers[k] for k in sorted(tiers)}, sources


def write_report(tiers: dict[str, dict[str, Any]], out: Path, command: str,
                 points: dict[str, dict[str, Any]] | None = None, sources: dict[str, list[str]] | None = None) -> Path:
    """docs/benchmarks.md from ``p2r-bench quality --json`` results (``tiers``; ``sources``: per tier, the runs
    they came from, :func:`merge_results`) and, where given, ``p2r-bench points --json`` results (``points``,
    keyed by tier)."""
    # Named after its report, so that one report does not overwrite another's plot.
    img = gap_plot(tiers, out.parent / 'img' / f'{out.stem}_reward_gap.png',
                   ('p2r', 'p2r_3d', 'p2r_3d_motion', 'hudor_plus', 'pixel_mse', 'oracle', 'env'))
    sims = ' and '.join(dict.fromkeys('Franka Kitchen' if k == 'K' else 'Meta-World 3' for k in tiers)) or 'Meta-World 3'
    lines = [f'# Reward-quality benchmark ({sims})', '',
             'Generated by the command below; every figure here comes from it. Regenerate with:', '',
             '```bash', command, '```', '']
    for key, tier in tiers.items():
        n_tasks = len(tier['tasks'])
        gen = tier.get('generation_seconds')
        timing = (f'Generation {gen / 60:.1f} min, evaluation ' if gen else 'Generation time not recorded; evaluation ')
        lines += [f'## {TIER_NAMES.get(key, key)}', '',
                  f'Dataset `{_shown(tier["dataset"])}`: {n_tasks} tasks, '
                  f'{sum(t["rollouts"] for t in tier["tasks"])} rollouts '
                  f'({sum(t["successes"] for t in tier["tasks"])} successes, '
                  f'{sum(t["hard"] for t in tier["tasks"])} hard near-misses), '
                  f'{tier["tasks"][0]["demos"] if tier["tasks"] else 0} demos per task. '
                  + timing + f'{tier["evaluation_seconds"] / 60:.1f} min ({tier.get("workers", 2)} worker '
                  f'process{"es" if tier.get("workers", 2) > 1 else ""}, this 2-core machine).', '',
                  'Mean over tasks, each the mean over the demos:', '']
        if sources and len(sources.get(key, ())) > 1:
            lines[-2:-2] = ['Methods by run, each method from the last run that has it: ' + '; '.join(sources[key]) + '.', '']
        lines += method_table(tier)
        lines += ['', f'Per task ({key}):', '']
        lines += task_table(tier, ('p2r', 'oracle', 'pixel_mse', 'hudor_plus', 'env'))
        errors = [e for t in tier['tasks'] for e in t['errors']]
        if errors:
            lines += ['', f'{len(errors)} scoring errors (first 5):', ''] + [f'- `{e}`' for e in errors[:5]]
        lines.append('')
    if points:
        from p2r_ros.bench.points import format_table, summarize as summarize_points

        lines += ['## Points against the ground truth (`p2r-bench points`)', '',
                  'Per task, the mean over its demos (and over the rollouts scored against each): precision '
                  '(the share of kept demo points on a body the demo moves; the worst demo in brackets), '
                  'coverage (the share of moved bodies with at least 3 kept points), kept points, the '
                  'oracle\'s points (the grid\'s seeds on moved bodies), matches within 3 px of their true '
                  'counterpart in the rollout\'s first frame; then TAP-Vid\'s delta_avg, occlusion accuracy '
                  'and Average Jaccard (at 256x256, queried on the first frame) and the goal error (median '
                  'distance in the demo\'s last frame, px at 256x256) of the demo\'s tracks, and the same '
                  'for the scorer\'s tracks in the rollouts. A demo that keeps no point counts as precision '
                  'and coverage 0.', '']
        for key, res in points.items():
            lines += [format_table(summarize_points(res), TIER_NAMES.get(key, key)), '']
    lines += ['## Success-minus-failure reward gap', '',
              'Mean reward of successful rollouts minus that of failed ones over normalized time, in units of '
              'each method\'s reward standard deviation (like the paper\'s Figure 3):', '',
              f'![reward gap](img/{img.name})', '',
              '## Methods', '']
    lines += [f'- `{m}`: {METHODS[m][2]}' for m in METHODS]
    lines += ['', '## Beside the paper', '',
              '| | P2R | HuDOR(+) | ROT | R3M | VIP | GVL | pixel-MSE | oracle |', '|---|---|---|---|---|---|---|---|---|',
              '| paper Table 1, Meta-World robot demo (AP) | '
              + ' | '.join(_f(PAPER_TABLE1[k]) for k in ('P2R', 'HuDOR', 'ROT', 'R3M', 'VIP', 'GVL')) + ' | - | - |']
    def ours(key: str) -> None:
        s = summarize(tiers[key])

        def ap(method: str) -> str:  # a run need not hold every method
            return _f(s[method]['all']['ap']) if method in s else '-'

        lines.append(f'| ours, tier {key} (AP) | {ap("p2r")} | {ap("hudor_plus")} | - | - | - | - | {ap("pixel_mse")} '
                     f'| {ap("oracle")} |')

    if 'A' in tiers:
        ours('A')
    lines.append('| paper Table 1, Franka Kitchen robot demo (AP) | '
                 + ' | '.join(_f(PAPER_TABLE1_FRANKA[k]) for k in ('P2R', 'HuDOR', 'ROT', 'R3M', 'VIP', 'GVL'))
                 + ' | - | - |')
    if 'K' in tiers:
        ours('K')
    lines += ['', 'Findings, the choices they drove, and the targets: [benchmark_findings.md](benchmark_findings.md).']
    lines += ['', 'What differs in the protocol: the paper scores RL replay-buffer episodes of six Meta-World tasks '
              '(Hammer, DrawerClose, DrawerOpen, BinPicking, ButtonPress, DoorOpen) with CoTracker2 and DINOv2; '
              'we score scripted-policy episodes of mixed quality (a third are hard near-misses: offset targets, '
              'stopping just short of success, moving the object the wrong way) of six other or overlapping tasks at '
              '128x128 from the corner3 camera (tier D: turned to the task object, at 256x256), with the offline LK '
              'tracker and the SIFT matcher, in 2-D by default. HuDOR+ is computed on '
              'P2R\'s points as the paper defines it; ROT, R3M, VIP and GVL need models we cannot download here.', '']
    if 'K' in tiers:
        lines += ['In Franka Kitchen the paper scores SlideDoor, OpenDoor and OpenMicrowave, with a human-teleoperated '
                  'robot demo; tier K scores six tasks (no hinge cabinet: out of our expert\'s reach) with our scripted '
                  'experts\' demos, from the front camera aimed at the task\'s object at 128x128. Its `env` reward is the '
                  'task\'s distance to its goal, negated, the quantity the success test thresholds (the environment\'s '
                  'own reward counts the tasks done). Nothing was tuned on tier K.', '']
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text('\n'.join(lines))
    return out
