"""`make demo`: the whole method on the embedded, generated two-condition route.

With ``--dataset demo`` (default) it renders the route, then calibrates and evaluates
baseline vs filtered matching. Other datasets: see README ("Running on real datasets").
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--dataset', default='demo')
    parser.add_argument('--out', default='out/demo')
    parser.add_argument('--num-places', type=int, default=200)
    args = parser.parse_args(argv)
    from fmap_vpr.cli import main as cli

    out = Path(args.out)
    t0 = time.time()
    if args.dataset != 'demo':
        print(f'unknown DATASET {args.dataset!r}: see README, "Running on real datasets"')
        return 2
    data = out / 'data'
    rc = cli(['generate-demo', '--out', str(data), '--num-places', str(args.num_places),
              '--condition', 'night'])
    if rc:
        return rc
    rc = cli(['evaluate', '--reference', str(data / 'reference'), '--query',
              str(data / 'query'), '--tolerance-frames', '2', '--calibration', '0:50',
              '--test', '50:', '--window', '10', '--json', str(out / 'evaluate.json'),
              '--plot', str(out / 'evaluate_pr.png')])
    print(f'demo finished in {time.time() - t0:.0f} s; outputs in {out}/')
    return rc


if __name__ == '__main__':
    sys.exit(main())
