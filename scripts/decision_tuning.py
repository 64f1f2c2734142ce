"""Choose the relocalisation check of the sequence rule on the tuning protocols only.

Runs the node's decision rule (:func:`fmap_vpr.decisions.run_decisions`, the default sequence
rule) on the protocols the defaults are chosen on (Gardens Point day_left <-> day_right,
Nordland 400:1500 and 2600:3500 in both directions; never the pairings docs/results.md
reports), for each number of frames a relocalisation claim must hold
(:data:`fmap_vpr.decisions.RELOCALIZE_FRAMES`; 1 = no check) and with the calibrated
thresholds scaled x1 to x5: at the calibrated thresholds the tuning sets have almost no
false accept to count, scaled ones show the failure mode. Prints accepted fraction / false
accepts per cell. Descriptors come from scripts/results.py's cache (``--cache``).

    python scripts/decision_tuning.py [--cache out/cache] [NAME_PART ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import fmap_vpr.decisions as decisions  # noqa: E402
from fmap_vpr.pipeline import PlaceRecognizer, mask_acceptance  # noqa: E402
from fmap_vpr.sequence import SequenceParams  # noqa: E402
from scripts.results import Pairing, calibrated_decisions  # noqa: E402

GP, NL = 'gardens_point', 'nordland_tiny'
TUNING = {
    'gp day_left->day_right': Pairing(f'{GP}/day_left', f'{GP}/day_right', slice(0, 50),
                                      slice(50, None), 2, 10),
    'gp day_right->day_left': Pairing(f'{GP}/day_right', f'{GP}/day_left', slice(0, 50),
                                      slice(50, None), 2, 10),
    'nordland summer->winter 400:1500': Pairing(f'{NL}/summer', f'{NL}/winter',
                                                slice(400, 500, 2), slice(500, 1500), 10, 10),
    'nordland summer->winter 2600:3500': Pairing(f'{NL}/summer', f'{NL}/winter',
                                                 slice(2600, 2700, 2), slice(2700, 3500), 10,
                                                 10),
    'nordland winter->summer 400:1500': Pairing(f'{NL}/winter', f'{NL}/summer',
                                                slice(400, 500, 2), slice(500, 1500), 10, 10),
    'nordland winter->summer 2600:3500': Pairing(f'{NL}/winter', f'{NL}/summer',
                                                 slice(2600, 2700, 2), slice(2700, 3500), 10,
                                                 10),
}
HOLD_FRAMES = (1, 2, 3, 5, 10)
SCALES = (1.0, 1.5, 2.0, 3.0, 5.0)


def main() -> int:
    """Print the table (one block per tuning protocol)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--cache', default='out/cache')
    parser.add_argument('names', nargs='*', help='run the protocols whose name holds these')
    args = parser.parse_args()
    for name, p in TUNING.items():
        if args.names and not any(part in name for part in args.names):
            continue
        t0 = time.time()
        res, db, qry, gt, test = calibrated_decisions(p, Path(args.cache))
        acc = mask_acceptance(res.mask)
        assert acc is not None and acc.sequence is not None
        print(f'{name}: calibrated sequence {acc.sequence.threshold:.4g}, single '
              f'{acc.single.threshold:.4g} ({time.time() - t0:.0f} s); accepted / false '
              'accepts at the thresholds x' + ', x'.join(f'{s:g}' for s in SCALES), flush=True)
        for hold in HOLD_FRAMES:
            cells = []
            for scale in SCALES:
                settings = decisions.DecisionSettings(
                    'sequence', acc.single.threshold * scale, acc.sequence.threshold * scale,
                    decisions.SOURCE_FIXED)
                recognizer = PlaceRecognizer(db, p.window, mask=res.mask, top_k=1,
                                             sequence=SequenceParams(), decision=settings)
                with mock.patch.object(decisions, 'RELOCALIZE_FRAMES', hold):
                    run = decisions.run_decisions(recognizer, qry[test],
                                                  test.astype(np.float64))
                s = run.summary(gt.matrix[test, run.best])
                cells.append(f'{s["accepted_fraction"]:.3f}/{s["false_accepts"]}')
            label = 'no check' if hold == 1 else f'hold {hold}'
            print(f'  {label:9s} ' + '  '.join(cells), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
