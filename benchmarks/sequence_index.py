"""Sequence matching with an approximate index vs the exhaustive sequence matcher.

Two parts (``python -m benchmarks.sequence_index --help``):

- ``agreement``: real query sequences (Nordland tiny winter 1500:2500 against all summer
  references, Gardens Point night_right against day_right), the default network and layer,
  all maps, the default sequence settings. Per frame: the same best sequence end as the
  exhaustive matcher, the quality's relative difference, and the same accepted decision at
  thresholds that accept a quarter and a half of the exhaustive run's full-sequence frames.
- ``cost``: per-frame wall time of ``SequenceMatcher.match`` (exhaustive and indexed) at
  100k references made as ``benchmarks/scale.py`` makes them (real summer descriptors plus
  blends; the float16 database of ``benchmarks/large_map.py``, memory-mapped), stretches of
  consecutive real winter queries (``--starts``, ``--frames`` each; a stamp gap between
  stretches resets both matchers), with the agreement of the two on that map and the
  precision of what each accepts at thresholds accepting 25% .. 100% of the exhaustive
  run's frames (ground truth below). Both sides are the nodes' code: the exhaustive one is
  :func:`fmap_vpr.pipeline.exact_matcher` (the calibration's exact float32 matcher, which
  streams a memory-mapped map in blocks: no copy of the map in memory, so 1M references
  fit), fed every frame's similarities from one streamed pass over the map (a pass per
  frame would read the whole map per frame); the indexed one is the stored index of
  :func:`fmap_vpr.pipeline.build_matcher`, which a recognition node over the database loads.

Ground truth of the large map: winter frame ``i`` is summer place ``i`` (+-10 references,
the Nordland pairing of ``scripts/results.py``). A real reference stands for its own place.
A blend ``w s_i + (1 - w) s_j`` (times noise) is no place of the route, so under the
**strict** rule (the one reported first) a match to a blend is always false: a robot acting
on it would take the pose of a reference that does not exist. The **dominant** rule is the
lenient reading: a blend stands for its heavier component (``w >= 0.5``: ``s_i``), which is
what its descriptor mostly shows. :func:`blend_sources` replays the random draws of
``write_references`` to know each blend's components.

Descriptors are described once and cached under ``--cache`` (Nordland as
``benchmarks/scale.py``, Gardens Point as ``scripts/results.py``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from benchmarks.calibration_scale import reset_peak, status_mib
from benchmarks.large_map import write_database
from benchmarks.scale import nordland
from benchmarks.timing import summary
from fmap_vpr.backbones import DEFAULT_BACKBONE, get_spec
from fmap_vpr.database import ReferenceDatabase
from fmap_vpr.index import IndexParams, set_threads
from fmap_vpr.matching import Matcher
from fmap_vpr.pipeline import build_matcher, exact_matcher
from fmap_vpr.pooling import flatten_descriptors
from fmap_vpr.sequence import SequenceMatcher, SequenceParams
from fmap_vpr.threads import limit_threads
from scripts.results import cached_descriptors

WINDOW = 10
#: Accept thresholds: the quality quantiles of the exhaustive run's full-sequence frames
#: that accept these shares of them (1 = every frame: the precision is that of the bests).
SHARES = (0.25, 0.5, 0.75, 0.9, 1.0)


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


#: Place of a reference that stands for no place of the route (a blend, strict rule).
NO_PLACE = -(10 ** 9)


def blend_sources(real_count: int, n: int, dim: int, seed: int = 0, block: int = 8192,
                  noise_rows: int = 8192) -> tuple[np.ndarray, ...]:
    """Return the components ``i``, ``j``, weights ``w`` and noise rows ``e`` of the blends.

    The blends are references ``real_count..n``; replays the draws of
    :func:`benchmarks.scale.write_references` with the same arguments (the noise values
    are drawn and dropped: they advance the generator).
    """
    rng = np.random.default_rng(seed)
    rng.standard_normal((noise_rows, dim), dtype=np.float32)
    parts: list[tuple[np.ndarray, ...]] = []
    for start in range(0, n, block):
        stop = min(n, start + block)
        m = (stop - start) - max(0, min(stop, real_count) - start)
        if m:
            i, j = rng.integers(0, real_count, (2, m))
            w = rng.uniform(0.2, 0.8, (m, 1)).astype(np.float32)[:, 0]
            parts.append((i, j, w, rng.integers(0, noise_rows, m)))
    if not parts:
        return (np.empty(0, np.int64),) * 2 + (np.empty(0, np.float32), np.empty(0, np.int64))
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


def reference_places(real_count: int, n: int, dim: int) -> dict[str, np.ndarray]:
    """Return the place (N,) each reference stands for, per ground-truth rule (docstring)."""
    own = np.arange(real_count)
    i, j, w, _ = blend_sources(real_count, n, dim)
    return {'strict': np.concatenate([own, np.full(i.size, NO_PLACE)]),
            'dominant': np.concatenate([own, np.where(w >= 0.5, i, j)])}


def compare(exhaustive: SequenceMatcher, indexed: SequenceMatcher, queries: np.ndarray,
            stamps: np.ndarray | None = None, truth: np.ndarray | None = None,
            tolerance: int = 0, places: dict[str, np.ndarray] | None = None,
            dump: Path | None = None, similarities: np.ndarray | None = None) -> dict:
    """Feed both matchers the same frames; return agreement, times and precisions.

    ``truth`` (M,): the true place of each frame; then the precision of the accepted
    frames (the best's place within ``tolerance`` of the truth) of both matchers.
    ``places`` maps a ground-truth rule to the place (N,) of each reference (default: a
    reference is its own place); each rule gets its precisions. ``dump``: write the
    per-frame results there (.npz). ``similarities`` (M, N): the exhaustive matcher's
    single-frame similarities of every frame, computed beforehand (one pass over a streamed
    map); the exhaustive side is then fed them as its :meth:`SequenceMatcher.match` feeds
    its own (``1 - s`` in float64), and its times leave the scan out.
    """
    m = len(queries)
    stamps = np.arange(m, dtype=float) if stamps is None else stamps
    out = {k: np.empty(m) for k in ('best_a', 'best_b', 'q_a', 'q_b', 'ms_a', 'ms_b')}
    warm = np.empty(m, dtype=bool)
    for i, q in enumerate(queries):
        t0 = time.perf_counter()
        a = (exhaustive.match(q, stamps[i], top_k=1) if similarities is None else
             exhaustive.update(1.0 - similarities[i].astype(np.float64), stamps[i], top_k=1))
        t1 = time.perf_counter()
        b = indexed.match(q, stamps[i], top_k=1)
        t2 = time.perf_counter()
        out['best_a'][i], out['q_a'][i], out['ms_a'][i] = a.best, a.quality, (t1 - t0) * 1e3
        out['best_b'][i], out['q_b'][i], out['ms_b'][i] = b.best, b.quality, (t2 - t1) * 1e3
        warm[i] = a.warming_up
    full = ~warm
    if dump is not None:
        np.savez(dump, warm=warm, truth=np.full(m, -1) if truth is None else truth, **out)
    same = out['best_a'] == out['best_b']
    rel = np.abs(out['q_b'] - out['q_a']) / np.maximum(out['q_a'], 1e-12)
    report = {'frames': int(m), 'full_sequence_frames': int(full.sum()),
              'same_best': float(same[full].mean()),
              'quality_rel_diff_median': float(np.median(rel[full & same])),
              'quality_rel_diff_p95': float(np.percentile(rel[full & same], 95)),
              'exhaustive_ms': summary(out['ms_a'][full]),
              'indexed_ms': summary(out['ms_b'][full])}
    for share in SHARES:
        t = float(np.quantile(out['q_a'][full], share))
        acc_a, acc_b = out['q_a'][full] <= t, out['q_b'][full] <= t
        report[f'accept_{share:g}'] = {
            'threshold': t, 'same_decision': float((acc_a == acc_b).mean()),
            'accepted_exhaustive': int(acc_a.sum()), 'accepted_indexed': int(acc_b.sum()),
            'accepted_both_same_best': int((acc_a & acc_b & same[full]).sum())}
        if truth is None:
            continue
        for rule, place in (places or {'': None}).items():
            suffix = f'_{rule}' if rule else ''
            for key, acc, best in (('exhaustive', acc_a, out['best_a']),
                                   ('indexed', acc_b, out['best_b'])):
                b = best[full].astype(np.int64)
                at = b if place is None else place[b]
                right = np.abs(at - truth[full]) <= tolerance
                report[f'accept_{share:g}'][f'precision_{key}{suffix}'] = (
                    float(right[acc].mean()) if acc.any() else None)
    return report


def agreement(cache: Path, log=_log) -> dict:
    """Real sections: exhaustive vs indexed sequence matching (default index settings)."""
    summer, winter = nordland(cache / 'descriptors')
    layer = get_spec(DEFAULT_BACKBONE).default_layer

    def gardens_point(folder: str) -> np.ndarray:
        pooled = cached_descriptors(DEFAULT_BACKBONE, f'gardens_point/{folder}', [layer],
                                    cache / 'results', log=log)[layer]
        return flatten_descriptors(pooled, None)

    # (references, queries, true references, tolerance: the pairings of scripts/results.py)
    sections = {'nordland_tiny summer->winter 1500:2500': (
                    summer, winter[1500:2500], np.arange(1500, 2500), 10),
                'gardens_point day_right->night_right': (
                    gardens_point('day_right'), gardens_point('night_right'), np.arange(200),
                    2)}
    out = {}
    limit_threads(1)
    set_threads(1)
    for name, (refs, queries, truth, tolerance) in sections.items():
        params = SequenceParams()
        exhaustive = SequenceMatcher.from_matcher(Matcher(refs, WINDOW, index='exact'), params)
        matcher = Matcher(refs, WINDOW, index='ivf')
        indexed = SequenceMatcher.from_matcher(matcher, params)
        out[name] = {'references': int(len(refs)), 'index': matcher.index.meta()['params'],
                     **compare(exhaustive, indexed, queries, truth=truth,
                               tolerance=tolerance)}
        log(f'{name}: {json.dumps(out[name]["accept_0.25"])} same best '
            f'{out[name]["same_best"]:.3f}')
    return out


def cost_sides(db: ReferenceDatabase, index_dir: Path,
               params: IndexParams | None = None) -> tuple[Matcher, Matcher]:
    """Return the exact and the indexed matchers of ``db`` (all maps), as the nodes make them.

    Exhaustive: :func:`fmap_vpr.pipeline.exact_matcher` (streamed from a memory-mapped
    ``db``); indexed: :func:`fmap_vpr.pipeline.build_matcher`'s index stored in (or loaded
    from) ``index_dir``, what a recognition node over ``db`` with that folder loads.
    """
    return exact_matcher(db, None, WINDOW), build_matcher(
        db, None, WINDOW, index='ivf', index_dir=index_dir, params=params,
        segments=db.session_ids())


def cost(workdir: Path, n: int = 100_000, frames: int = 200, train_size: int | None = None,
         starts: tuple[int, ...] = (1500,), dump: Path | None = None, keep: bool = False,
         log=_log) -> dict:
    """Per-frame cost, agreement and precision at ``n`` references (as benchmarks/scale.py).

    ``frames`` consecutive winter frames from each of ``starts`` (a stamp gap between two
    stretches resets both matchers). ``train_size``: train the index on fewer rows than the
    default (a quicker build; the per-frame cost of the sequence matcher hardly depends on
    it). ``dump``: write the per-frame bests and qualities there (.npz). ``keep``: keep the
    database and the index under ``workdir`` (else removed at the end; a kept pair is
    reused). Peak resident memory (``VmHWM``) is reset after the map is written (the pages
    of the file being written count in it) and read after the index build and at the end.
    """
    # One thread each for torch, numpy's BLAS and FAISS, as a node sets them
    # (fmap_vpr.ros.startup): numpy's OpenBLAS otherwise splits every small product of
    # the sparse matcher over both cores, which cost it 2.2x per frame here.
    limit_threads(1)
    set_threads(1)
    summer, winter = nordland(workdir / 'descriptors')
    t0 = time.perf_counter()
    path = write_database(workdir, n, workdir / 'descriptors', log=log)
    write_s = time.perf_counter() - t0
    index_dir = workdir / f'sequence_index_{n}'
    try:
        peak_write = status_mib('VmHWM')
        reset_peak()
        db = ReferenceDatabase.load(path, mmap=True)
        t0 = time.perf_counter()
        params = None if train_size is None else IndexParams(train_size=train_size)
        exact, matcher = cost_sides(db, index_dir, params)
        build_s = time.perf_counter() - t0
        peak_build = status_mib('VmHWM')
        truth = np.concatenate([np.arange(s, s + frames) for s in starts])
        stamps = truth + np.repeat(np.arange(len(starts)) * 10 * n, frames)  # gaps reset
        queries = winter[truth]
        t0 = time.perf_counter()
        sims = exact.batch_similarities(queries)[1]
        scan_s = time.perf_counter() - t0
        log(f'N={n}: streamed exact pass over {len(queries)} frames {scan_s:.0f} s')
        report = compare(SequenceMatcher.from_matcher(exact, SequenceParams()),
                         SequenceMatcher.from_matcher(matcher, SequenceParams()), queries,
                         stamps.astype(float), truth=truth, tolerance=10,
                         places=reference_places(len(summer), n, exact.dim), dump=dump,
                         similarities=sims)
        report.update(references=n, database_write_s=write_s, index_build_s=build_s,
                      index=asdict(params or IndexParams()), starts=list(starts),
                      frames_per_start=frames, memory_mapped=db.memory_mapped,
                      exhaustive_scan={'kind': 'one streamed pass, all frames',
                                       'total_s': scan_s,
                                       'ms_per_frame': scan_s * 1e3 / len(queries)},
                      peak_rss_mib={'database_write': peak_write, 'index_build': peak_build,
                                    'end': status_mib('VmHWM')},
                      rss_mib_end=status_mib('VmRSS'))
        log(f'N={n}: exhaustive {report["exhaustive_ms"]["median_ms"]:.1f} ms (+ scan '
            f'{scan_s * 1e3 / len(queries):.0f} ms), indexed '
            f'{report["indexed_ms"]["median_ms"]:.2f} ms per frame, same best '
            f'{report["same_best"]:.3f}, peak RSS {report["peak_rss_mib"]["end"]:.0f} MiB')
        return report
    finally:
        if not keep:
            path.unlink(missing_ok=True)
            shutil.rmtree(index_dir, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    """Run the parts asked for; print JSON."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--only', choices=('agreement', 'cost'), default=None)
    parser.add_argument('--cache', default=str(Path(tempfile.gettempdir()) / 'fmap_vpr_seqidx'))
    parser.add_argument('--references', type=int, default=100_000)
    parser.add_argument('--frames', type=int, default=200,
                        help='cost: consecutive query frames per start')
    parser.add_argument('--starts', default='1500',
                        help='cost: first winter frame of each stretch (comma-separated)')
    parser.add_argument('--dump', default=None, help='cost: per-frame results (.npz)')
    parser.add_argument('--train-size', type=int, default=None,
                        help='cost: index training rows (default: the index default)')
    parser.add_argument('--keep', action='store_true',
                        help='cost: keep the database and its index under --cache (reused)')
    args = parser.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    result = {}
    if args.only in (None, 'agreement'):
        result['agreement'] = agreement(cache)
    if args.only in (None, 'cost'):
        result['cost'] = cost(cache, args.references, args.frames, args.train_size,
                              tuple(int(x) for x in args.starts.split(',')),
                              Path(args.dump) if args.dump else None, args.keep)
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
