"""``p2r-bench``: benchmarks that print figures (never timed assertions).

    p2r-bench quality  --data .cache/bench --tiers A B C --report docs/benchmarks.md
    p2r-bench quality  --quick --data bags            # the plumbing check the tests run
    p2r-bench points   --data .cache/bench --tiers A D   # points, tracks, matches against the sim's truth
    p2r-bench gap      --data .cache/bench --tiers A D   # the gap to the oracle, stage by stage
    p2r-bench latency                                 # 640x480 RGB-D, node vs a bare rclpy subscriber
    p2r-bench node-path                               # the node's per-frame receive and worker cost, no DDS
    p2r-bench big-frame                               # service round trips while 36 MB frames are refused
    p2r-bench view-start                              # episode start at 640x480 on another calibrated camera
    p2r-bench soak --minutes 30                       # the node in one episode at 30 Hz: memory, loss, return
    p2r-bench throughput --data .cache/bench/tierA    # rescoring fps vs the decode-only floor
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from p2r_ros.cli.common import ArgumentParser, add_config_flags, cli_errors, configs_from, parse_overrides
from p2r_ros.config import scorer_config
from p2r_ros.errors import P2RError


#: The benchmark tiers: how each is recorded (``plan_dataset`` options, as ``p2r-sim dataset`` flags in
#: docs/benchmarks.md).
TIER_OPTIONS = {
    'A': {},                                       # the stock corner3 view at 128 px
    'B': {'rollout_camera': 'corner2'},            # rollouts seen from another camera
    'C': {'appearance_gap': True},                 # the objects' appearance changed
    'D': {'aim_at_object': True, 'size': 256},     # corner3 aimed at the task object, 256 px (a workcell's view)
    'E': {'embodiment_gap': True},                 # demos by a recoloured agent, no mask, also as mp4; A's rollouts
    # Franka Kitchen, its front camera aimed at the task's object, 128 px, its own 280-step episodes filmed every
    # third step; measured, never tuned on.
    'K': {'env': 'kitchen', 'camera': 'front', 'aim_at_object': True, 'max_steps': 280, 'stride': 3},
}
TIERS = tuple(TIER_OPTIONS)


def _generate(data: Path, tier: str, episodes: int, demos: int) -> None:
    """Record tier ``tier`` (``p2r-sim dataset`` with the tier's options) into ``data/tier<tier>``."""
    from p2r_ros.sim.dataset import DEFAULT_TASKS, build_dataset, plan_dataset

    out = data / f'tier{tier}'
    if tier == 'E':  # the rollouts are tier A's (the same seeds and camera): recorded there once, linked here
        if not (data / 'tierA').is_dir():
            _generate(data, 'A', episodes, demos)
        _link_rollouts(data / 'tierA', out)
        episodes = 0
    if TIER_OPTIONS[tier].get('env') == 'kitchen':  # every kitchen task with a scripted expert
        from p2r_ros.sim.kitchen import EXPERTS

        tasks: Sequence[str] = tuple(EXPERTS)
    else:
        tasks = DEFAULT_TASKS
    specs = plan_dataset(tasks, episodes, out, demos=demos, **{'stride': 2, **TIER_OPTIONS[tier]})
    errors = [r for r in build_dataset(specs, out, workers=2) if 'error' in r]
    if errors:
        first = errors[0]
        msg = f'{len(errors)} episode(s) of tier {tier} failed to record; the first: {first["path"]}: {first["error"]}'
        raise P2RError(msg)


def _link_rollouts(source: Path, out: Path) -> None:
    """Link every ``<task>/rollout_*`` bag of ``source`` into ``out`` (relative links; existing ones are kept)."""
    import os

    for bag in sorted(source.glob('*/rollout_*')):
        link = out / bag.parent.name / bag.name
        if not link.exists():
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(os.path.relpath(bag, link.parent), target_is_directory=True)


def _truth_bench_flags(p: argparse.ArgumentParser) -> None:
    """The flags of the benches that judge against the sim's truth tier by tier (points, gap)."""
    p.add_argument('--data', default='.cache/bench', help='folder of tier datasets (tierA/, tierD/, ...)')
    p.add_argument('--tiers', nargs='+', default=['A', 'D'], choices=TIERS)
    p.add_argument('--quick', action='store_true', help='treat --data as one dataset (e.g. bags)')
    p.add_argument('--demos', type=int, default=3, help='demos per task')
    p.add_argument('--rollouts', type=int, default=None, help='only the first N rollouts of a task')
    p.add_argument('--workers', type=int, default=2)
    p.add_argument('--tasks', nargs='+', default=None, help='only these task folders')
    p.add_argument('--json', default=None, help='write raw results here')
    p.add_argument('--markdown', default=None, help='write the tables here')
    p.add_argument('--set', action='append', default=[], metavar='NAME=VALUE', dest='overrides',
                   help='a scorer parameter (repeatable)')


def _per_tier(args: argparse.Namespace, what: str, evaluate: Callable[[Path], dict[str, Any]],
              table: Callable[[dict[str, Any], str], str]) -> int:
    """Evaluate each tier's dataset (or ``--data`` itself with ``--quick``), print its tables, write ``--json`` and
    ``--markdown``; 2 when a dataset is missing."""
    sets = {'': Path(args.data)} if args.quick else {k: Path(args.data) / f'tier{k}' for k in args.tiers}
    results, tables = {}, []
    for key, d in sets.items():
        if not d.is_dir():
            print(f'p2r-bench: {d} is missing; record it with `p2r-bench quality --tiers {key} --generate`',
                  file=sys.stderr)
            return 2
        print(f'{what}: evaluating {d}', flush=True)
        results[key or str(d)] = res = evaluate(d)
        tables.append(table(res, f'tier {key}' if key else str(d)))
        print(tables[-1], flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.markdown:
        Path(args.markdown).write_text('\n'.join(tables))
    return 0


def _print_results(res: dict[str, Any], json_path: str | None) -> int:
    """Print a bench's results as JSON, and write them to ``json_path`` when given; the exit status (0)."""
    text = json.dumps(res, indent=1)
    print(text)
    if json_path:
        Path(json_path).write_text(text)
    return 0


@cli_errors('p2r-bench')
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog='p2r-bench', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='cmd', required=True)
    q = sub.add_parser('quality', help='reward quality against the simulator (docs/benchmarks.md)')
    q.add_argument('--data', default='.cache/bench', help='folder of tierA/ tierB/ tierC/ datasets')
    q.add_argument('--tiers', nargs='+', default=['A', 'B', 'C', 'D', 'E'], choices=TIERS)
    q.add_argument('--generate', action='store_true', help='record missing datasets first (p2r-sim dataset)')
    q.add_argument('--episodes', type=int, default=54)
    q.add_argument('--demos', type=int, default=3, help='demos per task (recorded with --generate, and scored)')
    q.add_argument('--methods', nargs='+', default=None)
    q.add_argument('--workers', type=int, default=2)
    q.add_argument('--tasks', nargs='+', default=None, help='only these task folders')
    q.add_argument('--report', default=None, help='write the Markdown report here')
    q.add_argument('--json', default=None, help='write raw results here')
    q.add_argument('--quick', action='store_true', help='treat --data as one dataset; P2R only; print AP per task')
    q.add_argument('--set', action='append', default=[], metavar='NAME=VALUE', dest='overrides',
                   help='a scorer parameter for every P2R method, under the method\'s own (repeatable)')
    pt = sub.add_parser('points', help='selection, tracking and matching against the sim\'s ground truth')
    _truth_bench_flags(pt)
    gp = sub.add_parser('gap', help='the gap to the oracle by stage: selection, demo tracks, matches and rollout tracks '
                        'each replaced by the sim\'s truth')
    _truth_bench_flags(gp)
    gp.add_argument('--variants', nargs='+', default=None, help='only these variants (default: all)')
    lat = sub.add_parser('latency', help='live latency and sustained rate (640x480 RGB-D)')
    lat.add_argument('--cache', default='.cache/bench/latency')
    lat.add_argument('--compressed', action='store_true',
                     help='also measure the node on the same frames as jpeg and compressedDepth (its color_transport '
                          'and depth_transport), in the same run')
    lat.add_argument('--seconds', type=float, default=4.0, help='publishing time per rate')
    lat.add_argument('--json', default=None)
    lat.add_argument('--node-param', action='append', default=[], metavar='NAME:=VALUE',
                     help='a parameter for the node, e.g. frame_queue_size:=2 (repeatable)')
    npth = sub.add_parser('node-path', help="per-frame cost of the node's receive and worker path (no DDS)")
    npth.add_argument('--cache', default='.cache/bench/latency')
    npth.add_argument('--json', default=None)
    npth.add_argument('--kernels', choices=('numpy', 'compiled'), default='numpy',
                      help="the per-frame kernels: the node's numpy statements (default) or offline scoring's numba loops")
    bf = sub.add_parser('big-frame', help='service round trips while frames above max_image_pixels arrive')
    bf.add_argument('--cache', default='.cache/bench/latency')
    bf.add_argument('--width', type=int, default=4000)
    bf.add_argument('--height', type=int, default=3000)
    bf.add_argument('--frames', type=int, default=20)
    bf.add_argument('--rate', type=float, default=2.0, help='frames per second')
    bf.add_argument('--json', default=None)
    vs = sub.add_parser('view-start', help='episode start at 640x480: the demo\'s camera vs a calibrated other one')
    vs.add_argument('--cache', default='.cache/bench/latency')
    vs.add_argument('--repeats', type=int, default=5)
    vs.add_argument('--json', default=None)
    fb = sub.add_parser('filter-bc', help='behaviour cloning on each method\'s top-k episodes (paper Fig. 9)')
    fb.add_argument('--tasks', nargs='+', default=['drawer-open-v3'])
    fb.add_argument('--data', default='.cache/bench/filterbc', help='where the datasets are recorded (kept)')
    fb.add_argument('--episodes', type=int, default=100, help='episodes a task (about a third succeed)')
    fb.add_argument('--k', type=int, nargs='+', default=[10, 20, 40])
    fb.add_argument('--methods', nargs='+', default=None)
    fb.add_argument('--eval-episodes', type=int, default=50, help='simulator episodes per policy, unseen seeds')
    fb.add_argument('--bc-steps', type=int, default=2000, help='training batches per policy')
    fb.add_argument('--workers', type=int, default=2)
    fb.add_argument('--json', default=None)
    fb.add_argument('--markdown', default=None)
    fb.add_argument('--plot', default=None, help='a PNG of success rate against k')
    fb.add_argument('--from-json', nargs='+', default=None, metavar='JSON',
                    help='run nothing: the tables, mean and plot of earlier runs\' --json files together (a task '
                    'run again with other methods on the same dataset: one table with the methods of both)')
    sk = sub.add_parser('soak', help='the node in one long episode of 640x480 RGB-D: memory, loss, latency, return')
    sk.add_argument('--cache', default='.cache/bench/latency')
    sk.add_argument('--minutes', type=float, default=30.0, help='how long the episode runs (default 30)')
    sk.add_argument('--rate', type=float, default=30.0, help='frames per second (default 30)')
    sk.add_argument('--interval', type=float, default=60.0, help='seconds between reports (default 60)')
    sk.add_argument('--json', default=None)
    sk.add_argument('--node-param', action='append', default=None, metavar='NAME:=VALUE',
                    help='a parameter for the node (repeatable; default point_dims:=auto, 3-D points)')
    bk = sub.add_parser('backends', help='CPU speed of each tracker and matcher')
    bk.add_argument('--bag', default='bags/drawer-open-v3/rollout_000')
    rp = sub.add_parser('report', help='write docs/benchmarks.md from quality results saved with --json')
    rp.add_argument('json', nargs='+', help='files written by `p2r-bench quality --json` (a tier in several: each '
                    'method from the last file that has it)')
    rp.add_argument('--out', default='docs/benchmarks.md')
    rp.add_argument('--command', default='', help='the commands to print in the report')
    rp.add_argument('--points', nargs='*', default=[], help='files written by `p2r-bench points --json`')
    th = sub.add_parser('throughput', help='offline rescoring fps vs the decode-only floor')
    th.add_argument('--data', default='.cache/bench/tierA')
    th.add_argument('--max-bags', type=int, default=24)
    th.add_argument('--task', default=None, help="the task folder under --data (default: the first), e.g. "
                    "drawer-open-v3, whose demo keeps an object for object_tracker: icp to track")
    th.add_argument('--repeats', type=int, default=3, help='runs of each measurement (each is reported)')
    th.add_argument('--json', default=None)
    add_config_flags(th)
    args = parser.parse_args(argv)
    from p2r_ros.core import cvthreads

    cvthreads.single_threaded()  # as the node and the CLIs run OpenCV

    if args.cmd == 'quality':
        from p2r_ros.bench.quality import DEFAULT_METHODS, evaluate_tier, summarize

        methods = tuple(args.methods or DEFAULT_METHODS)
        data = Path(args.data)
        overrides = parse_overrides(args.overrides)
        scorer_config(overrides)  # refuse an unknown name or a bad value before any work
        if args.quick:
            tier = evaluate_tier(data, methods=tuple(args.methods or ('p2r',)), workers=args.workers,
                                 tasks=args.tasks, overrides=overrides)
            for t in tier['tasks']:
                for m, v in t['methods'].items():
                    print(f'{t["task"]} {m}: AP {v["all"]["ap"]:.3f} spearman_episode '
                          f'{v["all"]["spearman_episode"]:.3f}')
            if args.json:
                Path(args.json).write_text(json.dumps(tier, indent=1))
            return 0
        tiers = {}
        for key in args.tiers:
            d = data / f'tier{key}'
            if not d.is_dir():
                if not args.generate:
                    print(f'p2r-bench: {d} is missing; run with --generate to record it', file=sys.stderr)
                    return 2
                _generate(data, key, args.episodes, args.demos)
            print(f'tier {key}: evaluating {d}', flush=True)
            tiers[key] = evaluate_tier(d, methods=methods, workers=args.workers, tasks=args.tasks,
                                       max_demos=args.demos, overrides=overrides)
            s = summarize(tiers[key])
            for m in methods:
                a = s[m]['all']
                print(f'  {m:14s} AP {a["ap"]:.3f}  rho_ep {a["spearman_episode"]:.3f}  rho_step {a["spearman_step"]:.3f}')
        if args.json:
            Path(args.json).write_text(json.dumps(tiers, indent=1))
        if args.report:
            from p2r_ros.bench.report import write_report

            cmd = 'p2r-bench quality --data {} --tiers {} --generate --report {}'.format(
                args.data, ' '.join(args.tiers), args.report)
            print(f'report: {write_report(tiers, Path(args.report), cmd)}')
        return 0
    if args.cmd == 'points':
        from p2r_ros.bench import points

        overrides = parse_overrides(args.overrides)
        scorer_config(overrides)
        return _per_tier(args, 'points', lambda d: points.evaluate_tier(
            d, workers=args.workers, tasks=args.tasks, max_demos=args.demos, max_rollouts=args.rollouts,
            overrides=overrides), lambda res, title: points.format_table(points.summarize(res), title))
    if args.cmd == 'gap':
        from p2r_ros.bench import gap

        overrides = parse_overrides(args.overrides)
        scorer_config(overrides)
        variants = tuple(args.variants or gap.VARIANTS)
        unknown = [v for v in variants if v not in gap.VARIANTS]
        if unknown:
            raise P2RError(f'unknown variant(s) {", ".join(unknown)}; choose from {", ".join(gap.VARIANTS)}')
        return _per_tier(args, 'gap', lambda d: gap.evaluate_tier(
            d, workers=args.workers, tasks=args.tasks, max_demos=args.demos, max_rollouts=args.rollouts,
            overrides=overrides, variants=variants), lambda res, title: gap.format_table(gap.summarize(res), title))
    if args.cmd == 'backends':
        from p2r_ros.bench.backends import run as run_bk

        print(json.dumps(run_bk(Path(args.bag)), indent=1))
        return 0
    if args.cmd == 'report':
        from p2r_ros.bench.report import merge_results, write_report

        tiers, sources = merge_results([(Path(p).name, json.loads(Path(p).read_text())) for p in args.json])
        points = {}
        for path in args.points:
            points.update(json.loads(Path(path).read_text()))
        points = {k: points[k] for k in sorted(points)}
        print(f'report: {write_report(tiers, Path(args.out), args.command, points, sources)}')
        return 0
    if args.cmd == 'filter-bc':
        from p2r_ros.bench.filter_bc import DEFAULT_METHODS, Recipe, markdown, merge_tasks, plot, run_task
        from p2r_ros.bench.quality import METHODS

        methods = tuple(args.methods or DEFAULT_METHODS)
        unknown = [m for m in methods if m not in METHODS and m != 'random']
        if unknown:
            parser.error(f'unknown method(s) {", ".join(unknown)}; choose from {", ".join([*METHODS, "random"])}')
        t0 = time.monotonic()
        if args.from_json:
            tasks = merge_tasks([t for f in args.from_json for t in json.loads(Path(f).read_text())['tasks']])
        else:
            tasks = [run_task(t, Path(args.data), episodes=args.episodes, ks=args.k, methods=methods,
                              eval_episodes=args.eval_episodes, workers=args.workers,
                              recipe=Recipe(steps=args.bc_steps)) for t in args.tasks]
        res = {'tasks': tasks, 'seconds': sum(t['seconds']['total'] for t in tasks) if args.from_json
               else time.monotonic() - t0}
        text = markdown(res)
        print(text)
        per_task = res['seconds'] / len(tasks)
        print(f'filter-bc: {len(tasks)} task(s) in {res["seconds"] / 60:.1f} min, {per_task / 60:.1f} min a task; '
              f'the six dev tasks would take about {6 * per_task / 60:.0f} min')
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=1))
        if args.markdown:
            Path(args.markdown).write_text(text)
        if args.plot:
            print(f'plot: {plot(res, Path(args.plot))}')
        return 0
    if args.cmd == 'big-frame':
        from p2r_ros.bench.bigframe import run as big_frame

        res = big_frame(Path(args.cache), width=args.width, height=args.height, frames=args.frames, rate=args.rate)
        return _print_results(res, args.json)
    if args.cmd == 'node-path':
        from p2r_ros.bench.latency import node_path
        from p2r_ros.core import kernels

        if args.kernels == 'compiled':
            kernels.use_compiled()

        res = node_path(Path(args.cache))
        return _print_results(res, args.json)
    if args.cmd == 'view-start':
        from p2r_ros.bench.latency import view_start

        res = view_start(Path(args.cache), args.repeats)
        return _print_results(res, args.json)
    if args.cmd == 'soak':
        from p2r_ros.bench.soak import SOAK_NODE_PARAMS, run as run_soak

        if args.minutes <= 0 or args.rate <= 0 or args.interval <= 0:
            parser.error('--minutes, --rate and --interval must be positive')
        res = run_soak(Path(args.cache), seconds=60.0 * args.minutes, rate=args.rate, interval_s=args.interval,
                       node_params=tuple(args.node_param or SOAK_NODE_PARAMS), log=lambda line: print(line, flush=True))
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=1))
        return 0
    if args.cmd == 'latency':
        from p2r_ros.bench.latency import run

        res = run(Path(args.cache), seconds=args.seconds, node_params=tuple(args.node_param),
                  compressed=args.compressed)
        return _print_results(res, args.json)
    from p2r_ros.bench.throughput import run as run_tp

    t0 = time.time()
    res = run_tp(Path(args.data), Path('.cache/bench'), max_bags=args.max_bags, repeats=args.repeats,
                 config=configs_from(args)[0], task=args.task)
    res['seconds'] = time.time() - t0
    return _print_results(res, args.json)


if __name__ == '__main__':
    sys.exit(main())
