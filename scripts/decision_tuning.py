"""Choose the relocalisation check of the sequence rule on the tuning protocols only.

Runs the node's decision rule (:func:`fmap_vpr.decisions.run_decisions`, the default sequence
rule) on the protocols the defaults are chosen on (Gardens Point day_left <-> day_right,
Nordland 400:1500 and 2600:3500 in both directions; never the pairings docs/results.md
reports), for each number of frames a relocalisation claim must hold
(:data:`fmap_vpr.decisions.RELOCALIZE_FRAMES`; 1 = no check) and with the calibrated
thresholds scaled x1 to x5: at the calibrated thresholds the tuning sets have almost no
false accept to count, scaled ones show the failure mode. Prints accepted fraction / false
accepts per cell. Descriptors come from scripts/results.py's cache (``--cache``).

``--on-track``: instead, the default rule at the calibrated thresholds without and with
the calibrated on-track thresholds (:func:`fmap_vpr.acceptance.choose_on_track`), with the
best fraction any sequence threshold reaches at precision 0.99 (the oracle) beside.

    python scripts/decision_tuning.py [--cache out/cache] [--on-track] [NAME_PART ...]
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
    parser.add_argument('--on-track', action='store_true',
                        help='compare the default rule without and with the on-track '
                             'thresholds')
    parser.add_argument('names', nargs='*', help='run the protocols whose name holds these')
    args = parser.parse_args()
    for name, p in TUNING.items():
        if args.names and not any(part in name for part in args.names):
            continue
        t0 = time.time()
        res, db, qry, gt, test = calibrated_decisions(p, Path(args.cache))
        acc = mask_acceptance(res.mask)
        assert acc is not None and acc.sequence is not None
        if args.on_track:
            on_track_rows(name, p, res, acc, db, qry, gt, test, time.time() - t0)
            continue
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


def on_track_rows(name, p, res, acc, db, qry, gt, test, seconds) -> None:
    """Print the default rule at the calibrated thresholds without and with on-track ones."""
    calibrated = decisions.DecisionSettings.resolve('sequence', acc)
    plain = decisions.DecisionSettings('sequence', calibrated.single_threshold,
                                       calibrated.sequence_threshold, calibrated.source)
    oracle = next(e for e in res.report['decisions'] if e['default'])  # checked below
    track = acc.on_track
    assert track is not None
    print(f'{name} ({seconds:.0f} s): sequence {acc.sequence.threshold:.4g}, on-track '
          + ', '.join(f'{t:.4g}' for t in track.thresholds[:3])
          + f' ... (est. precision {track.estimated_precision[0]:.4f}, region '
          f'{track.region[0]} of {track.references} references, wrong sequences there '
          f'{track.wrong_on_track[0]})', flush=True)
    for label, settings in (('without', plain), ('with', calibrated)):
        recognizer = PlaceRecognizer(db, p.window, mask=res.mask, top_k=1,
                                     sequence=SequenceParams(), decision=settings)
        run = decisions.run_decisions(recognizer, qry[test], test.astype(np.float64))
        s = run.summary(gt.matrix[test, run.best])
        if label == 'with':
            assert s['accepted_fraction'] == oracle['accepted_fraction']  # the same code
        print(f'  {label:7s} on-track: precision {s["precision"]}, accepted '
              f'{s["accepted_fraction"]:.3f} (on track {run.on_track_fraction():.3f}), '
              f'false accepts {s["false_accepts"]}', flush=True)
    right = gt.matrix[test, run.best]
    print(f'  oracle (any one threshold on these qualities at precision 0.99): '
          f'{oracle_fraction(run.quality, right):.3f}', flush=True)


def oracle_fraction(quality: np.ndarray, right: np.ndarray, target: float = 0.99) -> float:
    """Return the largest fraction of frames one quality threshold accepts at ``target``."""
    order = np.argsort(quality, kind='stable')
    hits = np.cumsum(right[order])
    precision = hits / np.arange(1, order.size + 1)
    ok = np.flatnonzero(precision >= target)
    return float((ok.max() + 1) / order.size) if ok.size else 0.0


if __name__ == '__main__':
    raise SystemExit(main())
