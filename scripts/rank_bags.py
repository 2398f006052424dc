"""Each bundled task's rollouts (its own and ``bags/corner2/``'s) rescored against its ``demo_00``, ranked: does
every success rank above every failure? One line per task, the episodes best first (return, success)::

    python scripts/rank_bags.py [--set name=value ...]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import sys
import tempfile
from pathlib import Path

from p2r_ros.cli.rescore import main as rescore_main

BAGS = Path(__file__).resolve().parents[1] / 'bags'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE', help='a scorer parameter')
    args = parser.parse_args()
    tasks = sorted(p.parent for p in BAGS.glob('**/demo_00') if 'corner2' not in p.parts)
    extra = [x for s in args.set for x in ('--set', s)]
    wrong = 0
    for task in tasks:
        name = task.relative_to(BAGS)
        rollouts = sorted(task.glob('rollout_*')) + sorted((BAGS / 'corner2' / name).glob('rollout_*'))
        with tempfile.TemporaryDirectory() as tmp:
            log = io.StringIO()
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                rc = rescore_main(['--demo', str(task / 'demo_00'), '--out', tmp, *map(str, rollouts), '--no-plots',
                                   *extra])
            if rc != 0:
                print(f'{name}: rescoring failed:\n{log.getvalue()}', file=sys.stderr)
                return 1
            rows = list(csv.DictReader(io.StringIO((Path(tmp) / 'summary.csv').read_text())))
        won = [float(r['return']) for r in rows if r['sim_success'] == 'True']
        lost = [float(r['return']) for r in rows if r['sim_success'] != 'True']
        ok = not won or not lost or min(won) > max(lost)
        wrong += not ok
        shown = ', '.join(f"{Path(r['path']).resolve().relative_to(BAGS)} "
                          f"{float(r['return']):.2f} {'success' if r['sim_success'] == 'True' else 'failure'}"
                          for r in rows)
        print(f'{name}: {"every success first" if ok else "a failure above a success"}: {shown}')
    return 0 if not wrong else 3


if __name__ == '__main__':
    sys.exit(main())
