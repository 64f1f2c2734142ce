"""Indexed sequence matching: per-frame cost of two settings, alternated frame by frame.

``--compare blas``: numpy's BLAS on 1 thread (as a node) or 2. ``--compare naive`` (1
thread): the shipped exact similarities (:meth:`IndexedSequenceMatcher._fill`: rows read
per frame, products in cache-sized chunks, known rows looked up in place) or the naive
form :class:`NaiveFill` (one fresh float32 copy of every missing row, a gathered copy and a
product per frame, known and new rows merged and sorted).

The map of ``benchmarks/sequence_index.py`` ``cost`` (real Nordland summer descriptors plus
blends, float16, memory-mapped; its stored index), 100 consecutive real winter frames fed
to two :class:`~fmap_vpr.sequence_index.IndexedSequenceMatcher` of the same matcher,
alternated frame by frame (the BLAS pool set before each), so that both see the same load:

    python -m benchmarks.sequence_threads --references 30000 --cache DIR --compare blas
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.large_map import write_database
from benchmarks.scale import nordland
from benchmarks.sequence_index import cost_sides
from benchmarks.timing import summary
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.index import IndexParams, set_threads
from fmap_vpr.sequence import SequenceParams
from fmap_vpr.sequence_index import IndexedSequenceMatcher, as_float32
from fmap_vpr.threads import limit_threads


class NaiveFill(IndexedSequenceMatcher):
    """The exact similarities in their naive form (the same values, computed plainly)."""

    def _fill(self, slots: np.ndarray, needs: list[np.ndarray]) -> None:
        missing = [need[~np.isin(need, self._known[slot][0])]
                   for slot, need in zip(slots, needs, strict=True)]
        todo = np.unique(np.concatenate(missing))
        block = as_float32(self._source.rows.take(todo)) if todo.size else None
        for slot, need, new in zip(slots, needs, missing, strict=True):
            known, values = self._known[slot]
            keep = np.isin(known, need, assume_unique=True)
            fresh = np.empty(0)
            if new.size and block is not None:
                fresh = 1.0 - (block[np.searchsorted(todo, new)]
                               @ self._queries[slot]).astype(np.float64)
            merged = np.concatenate([known[keep], new])
            order = np.argsort(merged, kind='stable')
            self._known[slot] = (merged[order], np.concatenate([values[keep], fresh])[order])


def main(argv: list[str] | None = None) -> int:
    """Print the per-frame figures of both BLAS pool sizes and their agreement (JSON)."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--references', type=int, default=30_000)
    parser.add_argument('--cache', required=True)
    parser.add_argument('--start', type=int, default=1500)
    parser.add_argument('--compare', choices=('blas', 'naive'), default='blas')
    args = parser.parse_args(argv)
    work = Path(args.cache)
    work.mkdir(parents=True, exist_ok=True)
    set_threads(1)
    _, winter = nordland(work / 'descriptors')
    db = ReferenceDatabase.load(write_database(work, args.references, work / 'descriptors'),
                                mmap=True)
    _, matcher = cost_sides(db, work / f'index_{args.references}', IndexParams(train_size=4000))
    blas = args.compare == 'blas'
    # Side 1: as a node runs it; side 2: the other setting.
    sides = {1: IndexedSequenceMatcher(matcher, SequenceParams()),
             2: (IndexedSequenceMatcher if blas else NaiveFill)(matcher, SequenceParams())}
    ms: dict[int, list[float]] = {1: [], 2: []}
    out: dict[int, list[tuple[int, float]]] = {1: [], 2: []}
    for i, q in enumerate(winter[args.start:args.start + 100]):
        for b in ((1, 2) if i % 2 else (2, 1)):
            limit_threads(1, blas=b if blas else 1)
            t0 = time.perf_counter()
            r = sides[b].match(q, float(i), top_k=1)
            ms[b].append((time.perf_counter() - t0) * 1e3)
            out[b].append((r.best, r.quality))
    one, two = np.array(out[1]), np.array(out[2])
    full = slice(SequenceParams().length, None)  # full-sequence frames
    names = ('blas_1', 'blas_2') if blas else ('shipped', 'naive')
    json.dump({'references': args.references,
               names[0]: summary(np.array(ms[1][full])), names[1]: summary(np.array(ms[2][full])),
               'same_best': float((one[:, 0] == two[:, 0]).mean()),
               'quality_max_abs_diff': float(np.nanmax(np.abs(one[:, 1] - two[:, 1])))},
              sys.stdout, indent=1)
    print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
