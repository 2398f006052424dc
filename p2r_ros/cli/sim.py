"""``p2r-sim``: record Meta-World (or Franka Kitchen: ``--env kitchen``) episodes as rosbag2 MCAP bags.

    p2r-sim record --task drawer-open-v3 --mode expert --out ep_bag
    p2r-sim dataset --tasks drawer-open-v3 door-open-v3 --episodes 50 --out .cache/dataset
    p2r-sim dataset --env kitchen --tasks microwave kettle --episodes 30 --demos 3 --out .cache/kitchen
    p2r-sim multiview --episodes 3 --out .cache/train/mv   # several cameras at once: p2r-train descriptors
    p2r-sim trackdata --out .cache/train/tracks           # clips with true tracks: p2r-train tracker
    p2r-sim transcode bags/drawer-open-v3/rollout_000 rs_bag --layout realsense --lens plumb_bob:-0.15,0.05,0,0,0
"""

from __future__ import annotations

import argparse
import json
import sys

from p2r_ros.cli.common import ArgumentParser, cli_errors
from p2r_ros.errors import P2RError
from p2r_ros.sim.dataset import DEFAULT_TASKS
from p2r_ros.sim.policies import MODES, SCHEDULES


#: Per simulator: the defaults of --camera, --max-steps and --stride.
ENV_DEFAULTS = {'metaworld': {'camera': 'corner3', 'max_steps': 150, 'stride': 2},
                'kitchen': {'camera': 'front', 'max_steps': 280, 'stride': 3}}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument('--env', default='metaworld', choices=sorted(ENV_DEFAULTS),
                   help='simulator: metaworld (Meta-World 3, default) or kitchen (Franka Kitchen)')
    p.add_argument('--camera', default=None,
                   help='camera: a MuJoCo camera of Meta-World (default corner3), or front, left or right in the '
                        'kitchen (default front)')
    p.add_argument('--size', type=int, default=128, help='image width and height, px (default 128)')
    p.add_argument('--width', type=int, default=None, help='image width, px (overrides --size)')
    p.add_argument('--height', type=int, default=None, help='image height, px (overrides --size)')
    p.add_argument('--stride', type=int, default=None, help='record every STRIDE-th sim step (default 2; kitchen 3)')
    p.add_argument('--max-steps', type=int, default=None,
                   help='sim steps per episode (default 150; kitchen 280, its own episode length)')
    p.add_argument('--fovy', type=float, default=None, help='vertical field of view override, degrees')
    p.add_argument('--aim-at-object', action='store_true',
                   help='turn the camera, from where it stands, to look at the task object')
    p.add_argument('--depth-encoding', default='16UC1', choices=('16UC1', '32FC1'),
                   help='16UC1 millimetres (default, smaller) or 32FC1 metres')


def _env_defaults(args: argparse.Namespace) -> None:
    """Fill --camera, --max-steps and --stride from the simulator's defaults where not given."""
    for key, value in ENV_DEFAULTS[args.env].items():
        if getattr(args, key) is None:
            setattr(args, key, value)


def _check_tasks(tasks: list[str], env: str = 'metaworld') -> None:
    if env == 'kitchen':
        from p2r_ros.sim.kitchen import EXPERTS

        unknown = [t for t in tasks if t not in EXPERTS]
        if unknown:
            raise P2RError(f'no kitchen expert for {", ".join(unknown)}; the kitchen tasks are {", ".join(EXPERTS)}')
        return
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    unknown = [t for t in tasks if t not in ALL_V3_ENVIRONMENTS]
    if unknown:
        msg = f'unknown Meta-World task(s) {", ".join(unknown)}; e.g. {", ".join(DEFAULT_TASKS)}'
        raise P2RError(msg)


def _transcode(args: argparse.Namespace) -> int:
    from p2r_ros.io.images import DISTORTION_MODELS
    from p2r_ros.io.presets import CAMERA_PRESETS
    from p2r_ros.io.transcode import transcode_bag

    if args.layout not in CAMERA_PRESETS:
        raise P2RError(f'unknown --layout {args.layout!r}; choose one of {", ".join(CAMERA_PRESETS)}')
    lens = None
    if args.lens:
        model, _, coeffs = args.lens.partition(':')
        try:
            values = [float(c) for c in coeffs.split(',') if c.strip()]
        except ValueError:
            values = []
        if model not in DISTORTION_MODELS or len(values) != DISTORTION_MODELS[model]:
            raise P2RError(f'--lens {args.lens!r}: give MODEL:C1,...,Cn with MODEL one of '
                           f'{", ".join(f"{m} ({n} coefficients)" for m, n in DISTORTION_MODELS.items())}')
        lens = (model, values)
    out = transcode_bag(args.src, args.dst, out_topics=CAMERA_PRESETS[args.layout].topics, compress=not args.raw,
                        keep_raw=args.keep_raw, jpeg_quality=args.jpeg_quality, depth_encoding=args.depth_encoding,
                        distortion=lens)
    print(f'p2r-sim: wrote {out} ({args.layout} layout{", raw" if args.raw else ", compressed"}'
          f'{f", lens {lens[0]}" if lens else ""}); read it with --camera {args.layout}')
    return 0


@cli_errors('p2r-sim')
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog='p2r-sim', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('record', help='record one episode')
    rec.add_argument('--task', required=True)
    rec.add_argument('--mode', default='expert', choices=MODES)
    rec.add_argument('--params', default='{}', help='mode parameters as JSON, e.g. \'{"sigma": 0.5}\'')
    rec.add_argument('--seed', type=int, default=0)
    rec.add_argument('--out', required=True, help='bag directory to create')
    _common(rec)
    ds = sub.add_parser('dataset', help='record demos and mixed-quality rollouts for tasks')
    ds.add_argument('--tasks', nargs='+', default=None,
                    help='tasks (default: the benchmark\'s six; with --env kitchen, every kitchen task with an expert)')
    ds.add_argument('--episodes', type=int, default=50, help='rollouts per task')
    ds.add_argument('--demos', type=int, default=1, help='expert demos per task (distinct seeds)')
    ds.add_argument('--out', required=True)
    ds.add_argument('--workers', type=int, default=2)
    ds.add_argument('--seed', type=int, default=0)
    ds.add_argument('--schedule', default='mixed', choices=sorted(SCHEDULES))
    ds.add_argument('--rollout-camera', default=None, help='camera of the rollouts (viewpoint gap)')
    ds.add_argument('--appearance-gap', action='store_true',
                    help='rollouts with changed lighting, object colours and table tint')
    _common(ds)
    from p2r_ros.sim.multiview import FIXED_CAMERAS, TRAIN_TASKS

    mv = sub.add_parser('multiview', help='record scenes filmed by several calibrated RGB-D cameras at once '
                        '(training data of the descriptors matcher)')
    mv.add_argument('--tasks', nargs='+', default=list(TRAIN_TASKS),
                    help='Meta-World tasks (default: eleven of the tasks allowed to reach a model)')
    mv.add_argument('--episodes', type=int, default=3, help='episodes per task (default 3)')
    mv.add_argument('--cameras', nargs='+', default=list(FIXED_CAMERAS), help='fixed MuJoCo cameras to film with')
    mv.add_argument('--jitter-m', type=float, default=0.08, help='each camera moved by up to this, per episode (m)')
    mv.add_argument('--jitter-deg', type=float, default=8.0, help='and turned by up to this (degrees)')
    mv.add_argument('--size', type=int, default=128, help='image width and height, px (default 128)')
    mv.add_argument('--stride', type=int, default=8, help='film every STRIDE-th sim step (default 8)')
    mv.add_argument('--max-steps', type=int, default=150)
    mv.add_argument('--noise', type=float, default=0.3, help='std of the expert\'s action noise (default 0.3)')
    mv.add_argument('--seed', type=int, default=0)
    mv.add_argument('--workers', type=int, default=2)
    mv.add_argument('--out', required=True)
    from p2r_ros.sim.trackdata import TRAIN_TASKS as TRACK_TASKS

    td = sub.add_parser('trackdata', help='training clips for the learned tracker: randomized scenes and Meta-World '
                        'episodes of the training tasks, with true tracks and visibility (p2r-train tracker)')
    td.add_argument('--out', required=True)
    td.add_argument('--scenes', type=int, default=700, help='randomized-scene clips (default 700)')
    td.add_argument('--episodes', type=int, default=70, help='Meta-World episodes (default 70)')
    td.add_argument('--tasks', nargs='+', default=list(TRACK_TASKS),
                    help='Meta-World training tasks (default: all of the allowed list)')
    td.add_argument('--frames', type=int, default=24, help='frames per clip (default 24)')
    td.add_argument('--episode-frames', type=int, default=None,
                    help='frames per Meta-World clip, if not --frames (an episode has about 76)')
    td.add_argument('--clips-per-episode', type=int, default=3, help='clips cut from each Meta-World episode (default 3)')
    td.add_argument('--seed', type=int, default=0, help='another seed gives a disjoint set (validation: 1)')
    td.add_argument('--workers', type=int, default=2)
    tc = sub.add_parser('transcode', help='rewrite a recorded bag as a real camera driver records it: image_transport\'s '
                        'compressed topics, a driver\'s topic layout, a lens (docs/transports.md)')
    tc.add_argument('src', help='a bag recorded by p2r-sim (or any bag with the sim\'s topics)')
    tc.add_argument('dst', help='the bag to write')
    tc.add_argument('--layout', default='sim', help='topic layout of the new bag: realsense, orbbec, zed or sim')
    tc.add_argument('--raw', action='store_true', help='keep raw Images (only --layout and --lens change)')
    tc.add_argument('--keep-raw', action='store_true', help='write the raw topics beside the compressed ones')
    tc.add_argument('--jpeg-quality', type=int, default=90)
    tc.add_argument('--depth-encoding', default='16UC1', choices=('16UC1', '32FC1'),
                    help='compressedDepth of millimetres (16UC1, default) or of quantized inverse depth (32FC1)')
    tc.add_argument('--lens', default='', metavar='MODEL:C1,C2,...',
                    help='warp the images as a lens of this camera_info distortion would, and write its model and '
                         'coefficients into camera_info, e.g. plumb_bob:-0.15,0.05,0.0005,-0.0005,0')
    args = parser.parse_args(argv)
    if args.cmd == 'transcode':
        return _transcode(args)
    from p2r_ros.sim.recorder import EpisodeSpec, record_episode

    if args.cmd == 'trackdata':
        from p2r_ros.sim.trackdata import build_trackdata, plan_trackdata

        scenes, episodes = plan_trackdata(args.out, scenes=args.scenes, episodes=args.episodes, seed=args.seed,
                                          frames=args.frames, tasks=tuple(args.tasks),
                                          episode_frames=args.episode_frames,
                                          clips_per_episode=args.clips_per_episode)
        results = build_trackdata(scenes, episodes, workers=args.workers)
        errors = [r for r in results if 'error' in r]
        for r in errors[:10]:
            print(f'p2r-sim: {r["out"]}: {r["error"]}', file=sys.stderr)
        print(f'p2r-sim: {len(results) - len(errors)} jobs done, {len(errors)} failed')
        return 1 if len(errors) > len(results) // 10 else 0

    if args.cmd == 'multiview':
        from p2r_ros.sim.multiview import build_multiview, plan_multiview

        _check_tasks(args.tasks)
        from p2r_ros.sim.trackdata import check_train_tasks

        check_train_tasks(args.tasks)  # multi-view bags train the descriptors: only the allowed tasks
        if len(args.cameras) < 2:
            raise P2RError('--cameras needs at least two cameras')
        specs = plan_multiview(args.tasks, args.episodes, args.out, seed=args.seed, cameras=tuple(args.cameras),
                               jitter_m=args.jitter_m, jitter_deg=args.jitter_deg, size=args.size,
                               stride=args.stride, max_steps=args.max_steps, noise=args.noise)
        results = build_multiview(specs, workers=args.workers)
        errors = [r for r in results if 'error' in r]
        for r in errors:
            print(f'p2r-sim: {r["out"]}: {r["error"]}', file=sys.stderr)
        print(f'p2r-sim: {len(results) - len(errors)} multi-view episodes recorded, {len(specs) - len(results)} '
              f'already there, {len(errors)} failed')
        return 1 if errors else 0

    _env_defaults(args)
    if args.cmd == 'dataset' and args.tasks is None:
        from p2r_ros.sim.kitchen import EXPERTS

        args.tasks = list(EXPERTS) if args.env == 'kitchen' else list(DEFAULT_TASKS)
    _check_tasks([args.task] if args.cmd == 'record' else args.tasks, args.env)
    if args.env == 'kitchen':  # before any worker starts: the episode refuses it too, but one per process
        from p2r_ros.sim.kitchen import require_camera

        for cam in (args.camera, getattr(args, 'rollout_camera', None)):
            if cam is not None:
                try:
                    require_camera(cam)
                except ValueError as err:
                    raise P2RError(str(err)) from None
    if args.cmd == 'record':
        try:
            params = json.loads(args.params)
        except json.JSONDecodeError as err:
            raise P2RError(f'--params is not valid JSON: {err}') from err
        summary = record_episode(EpisodeSpec(
            task=args.task, out=args.out, seed=args.seed, mode=args.mode, params=params, camera=args.camera,
            width=args.width or args.size, height=args.height or args.size, stride=args.stride, max_steps=args.max_steps,
            depth_encoding=args.depth_encoding, fovy=args.fovy, aim_at_object=args.aim_at_object, env=args.env))
        print(json.dumps(summary))
        return 0
    from p2r_ros.sim.dataset import build_dataset, plan_dataset

    specs = plan_dataset(args.tasks, args.episodes, args.out, demos=args.demos, seed=args.seed,
                         camera=args.camera, rollout_camera=args.rollout_camera, size=args.size,
                         stride=args.stride, max_steps=args.max_steps, depth_encoding=args.depth_encoding,
                         schedule=args.schedule, appearance_gap=args.appearance_gap, fovy=args.fovy,
                         aim_at_object=args.aim_at_object, env=args.env)
    results = build_dataset(specs, args.out, workers=args.workers)
    errors = [r for r in results if 'error' in r]
    for r in errors:
        print(f'p2r-sim: {r["path"]}: {r["error"]}', file=sys.stderr)
    return 1 if errors else 0


if __name__ == '__main__':
    sys.exit(main())
