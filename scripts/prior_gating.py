"""Accuracy and per-frame cost of the search with and without a position prior.

Usage: ``python scripts/prior_gating.py REFERENCE_BAG QUERY_BAG [--layer conv3 --crop 20,60]
[--noise 10] [--radius 50] [--tolerance 30]``. The database is described from the reference
bag, the query's positions (its own poses or GPS, in the database's frame) are the ground
truth, and the prior is that position plus Gaussian noise of ``--noise`` m per axis (a
localiser's error). Each query is matched globally and gated (the references within
``--radius`` m of the prior, :class:`fmap_vpr.prior.PriorGate`); the two searches are timed
interleaved, frame by frame. Prints recall@1 (best within ``--tolerance`` m), the precision
of the accepted matches (quality <= ``--threshold``) and the median / p95 matching time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fmap_vpr.bags.describe import describe_bag
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.pipeline import PlaceRecognizer
from fmap_vpr.prior import PositionPrior, PriorGate
from fmap_vpr.threads import limit_threads


def main() -> None:
    """Run the comparison and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('reference_bag')
    ap.add_argument('query_bag')
    ap.add_argument('--backbone', default='efficientnet_lite0')
    ap.add_argument('--layer', default='conv3')
    ap.add_argument('--crop', default='20,60')
    ap.add_argument('--noise', type=float, default=10.0)
    ap.add_argument('--radius', type=float, default=50.0)
    ap.add_argument('--tolerance', type=float, default=30.0)
    ap.add_argument('--threshold', type=float, default=0.1)
    ap.add_argument('--window', type=int, default=20)
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()
    limit_threads(1)  # as the recognition node runs its matcher (idle BLAS threads spin)
    crop = tuple(int(v) for v in args.crop.split(','))
    extractor = FeatureExtractor(args.backbone, args.layer, crop=crop)
    db = describe_bag(extractor, args.reference_bag, progress=False)
    query = describe_bag(extractor, args.query_bag, progress=False, into=db.position_frame)
    rec = PlaceRecognizer(db, args.window, top_k=1, threshold=args.threshold)
    gate = PriorGate(db.positions, radius=args.radius, timeout=1.0, max_radius=1e6)
    rng = np.random.default_rng(args.seed)
    noise = rng.normal(0.0, args.noise, size=(len(query), 2))
    results = {'global': [], 'gated': []}
    times = {'global': [], 'gated': []}
    reasons: dict[str, int] = {}
    for i, pooled in enumerate(query.descriptors):
        prior = PositionPrior(query.stamps[i], query.positions[i] + [*noise[i], 0.0])
        t0 = time.perf_counter()
        best = rec.recognise(pooled)[0]
        t1 = time.perf_counter()
        rows, reason = gate.rows(prior, query.stamps[i])
        gated = rec.recognise(pooled, rows)[0]
        t2 = time.perf_counter()
        times['global'].append(t1 - t0)
        times['gated'].append(t2 - t1)
        results['global'].append(best)
        results['gated'].append(gated)
        key = reason.split(':')[0]
        reasons[key] = reasons.get(key, 0) + 1
    print(f'{len(db)} references, {len(query)} queries, prior noise {args.noise:g} m per '
          f'axis, radius {args.radius:g} m, tolerance {args.tolerance:g} m; gate: {reasons}')
    print(f'{"search":8s} {"R@1":>6s} {"accepted":>9s} {"precision":>10s} '
          f'{"median ms":>10s} {"p95 ms":>8s}')
    for name, found in results.items():
        pos = np.array([c.position for c in found])
        correct = np.linalg.norm(pos - query.positions, axis=1) <= args.tolerance
        accepted = np.array([c.accepted for c in found])
        precision = correct[accepted].mean() if accepted.any() else float('nan')
        ms = np.array(times[name]) * 1e3
        print(f'{name:8s} {correct.mean():6.3f} {int(accepted.sum()):9d} {precision:10.3f} '
              f'{np.median(ms):10.3f} {np.percentile(ms, 95):8.3f}')


if __name__ == '__main__':
    main()
