"""The cost of re-ranking as a node runs it: the second output and the re-ranking per frame.

``describe_one`` of the default extractor and ``describe_frame`` of one with the local
layer (the graph's second output), alternated frame by frame in one run (compare the ratio:
this host runs the same work up to 1.6x slower after a thread sleeps); then
``PlaceRecognizer.recognise_frame`` with and without re-ranking (single-frame and sequence
rules) and the re-ranked similarities alone, against the 200 Gardens Point day_right
references. Network and BLAS at 1 thread, as a node with ``num_threads: 1``.

    flock /tmp/fmap-heavy.lock python -m benchmarks.rerank_cost
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fmap_vpr.threads import limit_threads

SHARED = Path(os.environ.get('FMAP_VPR_SHARED',
                             Path(__file__).resolve().parents[2] / 'shared')) / 'datasets'


def median_ms(run: Callable[[int], object], count: int, repeats: int) -> float:
    """Median wall time (ms) of ``run(i)`` over ``repeats`` passes of ``count`` calls."""
    times = []
    for _ in range(repeats):
        for i in range(count):
            t0 = time.perf_counter()
            run(i)
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> int:
    """Print the figures (see the module docstring)."""
    limit_threads(1)
    from fmap_vpr.database import ReferenceDatabase
    from fmap_vpr.decisions import DecisionSettings
    from fmap_vpr.extractor import FeatureExtractor
    from fmap_vpr.images import list_images, read_image
    from fmap_vpr.pipeline import PlaceRecognizer
    from fmap_vpr.rerank import DEFAULT_LOCAL_LAYER, RerankSettings
    from fmap_vpr.sequence import SequenceParams

    gp = SHARED / 'gardens_point'
    frames = [read_image(p) for p in list_images(gp / 'night_right')[:20]]
    plain = FeatureExtractor(num_threads=1)
    both = FeatureExtractor(num_threads=1, local_layer=DEFAULT_LOCAL_LAYER)
    for f in frames[:5]:  # warm up both
        plain.describe_one(f)
        both.describe_frame(f)
    a, b = [], []
    for _ in range(10):  # alternated: the same conditions for both
        for f in frames:
            t0 = time.perf_counter()
            plain.describe_one(f)
            a.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            both.describe_frame(f)
            b.append(time.perf_counter() - t0)
    ma, mb = 1e3 * np.median(a), 1e3 * np.median(b)
    print(f'describe_one 1 thread ({plain.runtime.name}): default {ma:.2f} ms, with the '
          f'local output {mb:.2f} ms, ratio {mb / ma:.3f} (median of {len(a)})')
    refs = [read_image(p) for p in list_images(gp / 'day_right')]
    rp, rl = FeatureExtractor(local_layer=DEFAULT_LOCAL_LAYER).describe_with_local(refs)
    db = ReferenceDatabase(rp, plain.metadata()).with_local(rl, DEFAULT_LOCAL_LAYER)
    qp, ql = zip(*[both.describe_frame(f) for f in frames], strict=True)
    n = len(frames)
    for rule in ('single', 'sequence'):
        for name, settings in (('plain', None), ('rerank', RerankSettings(DEFAULT_LOCAL_LAYER))):
            rec = PlaceRecognizer(db, 10, sequence=SequenceParams(), rerank=settings,
                                  decision=DecisionSettings.resolve(rule, None, 0.1))
            local = ql if settings else [None] * n
            ms = median_ms(lambda i, rec=rec, local=local: rec.recognise_frame(
                qp[i], float(i), local=local[i]), n, 5)
            print(f'recognise_frame ({rule} rule, {len(db)} refs, BLAS 1 thread) {name}: '
                  f'{ms:.2f} ms')
    rr = PlaceRecognizer(db, 10, rerank=RerankSettings(DEFAULT_LOCAL_LAYER))
    rows = [rr.describe_query(qp[i], ql[i]) for i in range(n)]
    flat = PlaceRecognizer(db, 10)
    queries = [flat.describe_query(qp[i]) for i in range(n)]
    ms_rr = median_ms(lambda i: rr.matcher.similarities(rows[i]), n, 5)
    ms_plain = median_ms(lambda i: flat.matcher.similarities(queries[i]), n, 5)
    print(f're-ranked similarities per query: {ms_rr:.2f} ms (plain similarities '
          f'{ms_plain:.3f} ms)')
    print(f'bytes per place: local {rl[0].nbytes}, pooled float32 {rp[0].nbytes}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
