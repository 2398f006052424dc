"""``p2r-train``: train the learned backends that can be trained on this machine.

    p2r-sim multiview --out .cache/train/mv                 # multi-view RGB-D bags (11 non-benchmark tasks)
    p2r-train descriptors --data .cache/train/mv --out p2r_ros/weights/descriptors.pt
    p2r-sim trackdata --out .cache/train/tracks && p2r-sim trackdata --out .cache/train/tracks_val --scenes 60 \
        --episodes 12 --seed 1
    p2r-train tracker --data .cache/train/tracks --val .cache/train/tracks_val --out p2r_ros/weights/ptrack.pt

``descriptors`` trains the ``descriptors`` matcher's network (Dense Object Nets) on bags in which two or more
calibrated RGB-D cameras film one scene at the same instants: ``<ns>/color/image_raw``, ``<ns>/depth/image_raw``,
``<ns>/color/camera_info`` per camera and the cameras' poses in ``/tf_static``. A folder given as ``--data`` is
searched for bags (folders with a ``metadata.yaml``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from p2r_ros.cli.common import ArgumentParser, cli_errors
from p2r_ros.errors import InputError


def find_bags(paths: list[str]) -> list[Path]:
    """The bags at or under ``paths``, sorted; :class:`InputError` when there are none."""
    bags: list[Path] = []
    for p in map(Path, paths):
        if (p / 'metadata.yaml').is_file():
            bags.append(p)
        elif p.is_dir():
            bags += sorted(m.parent for m in p.rglob('metadata.yaml'))
        else:
            raise InputError(f'{p} is neither a bag nor a folder of bags')
    if not bags:
        raise InputError(f'no bag (a folder with metadata.yaml) under {", ".join(paths)}; record some with '
                         'p2r-sim multiview')
    return bags


@cli_errors('p2r-train')
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog='p2r-train', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='cmd', required=True)
    d = sub.add_parser('descriptors', help='train the descriptors matcher on multi-view RGB-D bags')
    d.add_argument('--data', nargs='+', required=True, help='multi-view bags, or folders of them')
    d.add_argument('--out', required=True, help='weights file to write (a JSON report is written beside it)')
    d.add_argument('--iters', type=int, default=4000, help='training iterations (default 4000, as the shipped weights)')
    d.add_argument('--batch', type=int, default=4, help='view pairs per iteration (default 4)')
    d.add_argument('--lr', type=float, default=1e-3, help='Adam learning rate, cosine-decayed (default 1e-3)')
    d.add_argument('--dim', type=int, default=16, help='descriptor dimension (default 16)')
    d.add_argument('--seed', type=int, default=0)
    d.add_argument('--threads', type=int, default=0, help='torch CPU threads (default: torch\'s own choice)')
    d.add_argument('--input-px', type=int, default=128, help='the images\' longer side, px (default 128)')
    d.add_argument('--color-suffix', default='/color/image_raw')
    d.add_argument('--depth-suffix', default='/depth/image_raw')
    d.add_argument('--info-suffix', default='/color/camera_info')
    t = sub.add_parser('tracker', help='train the ptrack point tracker on clips with true tracks (p2r-sim trackdata)')
    t.add_argument('--data', nargs='+', required=True, help='folders of clips (.npz) made by p2r-sim trackdata')
    t.add_argument('--val', nargs='*', default=[], help='folders of held-out clips: TAP-Vid figures in the report')
    t.add_argument('--out', required=True, help='weights file to write (a JSON report is written beside it)')
    t.add_argument('--iters', type=int, default=2000, help='training iterations (default 2000, as the shipped weights)')
    t.add_argument('--batch', type=int, default=8, help='clips per iteration (default 8)')
    t.add_argument('--targets', type=int, default=5, help='later frames per clip and iteration (default 5)')
    t.add_argument('--points', type=int, default=64, help='points per clip and iteration (default 64)')
    t.add_argument('--lr', type=float, default=2e-3, help='AdamW learning rate, cosine-decayed (default 2e-3)')
    t.add_argument('--seed', type=int, default=0)
    t.add_argument('--threads', type=int, default=0, help='torch CPU threads (default: torch\'s own choice)')
    t.add_argument('--init', default='', help='weights to start from (a fine-tune, e.g. p2r_ros/weights/ptrack.pt)')
    t.add_argument('--query-template', type=float, default=0.0,
                   help='share of clips trained with the query frame\'s feature as the second template, as the '
                        'tracker keeps it by default (default 0)')
    args = parser.parse_args(argv)
    if args.cmd == 'tracker':
        from p2r_ros.train.tracker import train_from_clips

        if args.iters < 1 or args.batch < 1 or args.targets < 1 or args.points < 1:
            raise InputError('--iters, --batch, --targets and --points must be at least 1')
        if not 0.0 <= args.query_template <= 1.0:
            raise InputError(f'--query-template is a share, from 0 to 1 (got {args.query_template})')
        report = train_from_clips(args.data, args.out, val=args.val, iters=args.iters, batch=args.batch,
                                  targets=args.targets, points=args.points, lr=args.lr, seed=args.seed,
                                  threads=args.threads, init=args.init or None,
                                  query_template=args.query_template)
        print(f'p2r-train: wrote {args.out} ({report["iters"]} iterations in {report["seconds"]} s; loss '
              f'{report["loss"][0]} -> {report["loss"][-1]})')
        return 0
    from p2r_ros.train.descriptors import train_from_bags

    if args.iters < 1 or args.batch < 1:
        raise InputError('--iters and --batch must be at least 1')
    bags = find_bags(args.data)
    report = train_from_bags(bags, args.out, input_px=args.input_px, iters=args.iters, batch=args.batch, lr=args.lr,
                             dim=args.dim, seed=args.seed, threads=args.threads or None,
                             topics={'color': args.color_suffix, 'depth': args.depth_suffix, 'info': args.info_suffix})
    print(f'p2r-train: wrote {args.out} ({report["iters"]} iterations in {report["seconds"]} s; loss '
          f'{report["loss_first_100"]} -> {report["loss_last_100"]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
