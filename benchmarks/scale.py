"""Scale benchmark: an approximate index vs the exact scan at 100k .. 1M references.

References: the 3576 real Nordland summer descriptors of the default network (all maps, 3360
values) first, then references made from them: each a blend ``w s_i + (1 - w) s_j`` of two
random summer places (``w`` uniform in 0.2..0.8) times a row of per-value log-normal noise
(sigma 0.25, one of 8192 drawn rows), so that no two are alike and none is a copy of a real
one. Queries: 100 real winter
frames spread over the route. The unit float16 references are written once, as a .npy file
under the work folder (never the repository), and each size is a prefix of it; the file is
removed at the end.

Per size: the index build time and size, ms per query of ``Matcher.match`` with the index
(FAISS on one thread), the agreement of its best reference with the exact scan's, the
quality's difference where they agree, and the exact scan's ms per query (the float16
matrix-vector product of the exact float16 matcher, over the same memory-mapped rows).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from benchmarks.timing import resident_mib, summary
from fmap_vpr.backbones import DEFAULT_BACKBONE
from fmap_vpr.describe import describe_paths
from fmap_vpr.extractor import FeatureExtractor
from fmap_vpr.images import list_images
from fmap_vpr.index import ApproximateIndex, FileRows, IndexParams, set_threads
from fmap_vpr.matching import Matcher
from fmap_vpr.pooling import flatten_descriptors
from scripts.results import SHARED

SIZES = (100_000, 300_000, 1_000_000)
QUICK_SIZES = (20_000, 60_000)
QUERIES = 100
#: Rwindow of the Nordland config.
WINDOW = 10
#: Targets of the scale section (reported, never asserted).
TARGET_MS = 10.0
TARGET_AGREEMENT = 0.99
NORDLAND = 'nordland_tiny'


def nordland(cache_dir: str | Path, backbone: str = DEFAULT_BACKBONE) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """Return flattened summer and winter descriptors (all maps) of Nordland (cached)."""
    extractor = FeatureExtractor(backbone, batch_size=16)
    out = []
    for season in ('summer', 'winter'):
        pooled = describe_paths(extractor, list_images(SHARED / NORDLAND / season),
                                desc=season, progress=False, cache_dir=cache_dir)
        out.append(flatten_descriptors(pooled, None))
    return out[0], out[1]


def write_references(real: np.ndarray, n: int, path: str | Path, seed: int = 0,
                     block: int = 8192, noise_rows: int = 8192) -> Path:
    """Write ``n`` unit float16 references (``real`` first, then blends) to ``path`` (.npy).

    Blend ``k`` is ``(w s_i + (1 - w) s_j) * e_k`` with ``e_k`` one of ``noise_rows`` drawn
    log-normal rows (sigma 0.25): drawing 3.4e9 fresh values for a million references
    would take minutes, and the (i, j, w, e) quadruples are distinct anyway.
    """
    rng = np.random.default_rng(seed)
    real = np.asarray(real, dtype=np.float32)
    noise = np.exp(0.25 * rng.standard_normal((noise_rows, real.shape[1]), dtype=np.float32))
    out = np.lib.format.open_memmap(path, mode='w+', dtype=np.float16,
                                    shape=(n, real.shape[1]))
    for start in range(0, n, block):
        stop = min(n, start + block)
        rows = np.empty((stop - start, real.shape[1]), dtype=np.float32)
        real_part = max(0, min(stop, real.shape[0]) - start)
        if real_part:
            rows[:real_part] = real[start:start + real_part]
        m = rows.shape[0] - real_part
        if m:
            i, j = rng.integers(0, real.shape[0], (2, m))
            w = rng.uniform(0.2, 0.8, (m, 1)).astype(np.float32)
            e = noise[rng.integers(0, noise_rows, m)]
            rows[real_part:] = (w * real[i] + (1 - w) * real[j]) * e
        rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
        out[start:stop] = rows
    out.flush()
    del out
    return Path(path)


def time_exact_scan(path: Path, n: int, queries: np.ndarray, repeats: int) -> dict:
    """Time the exact float16 matcher's product over the first ``n`` rows (ms per query)."""
    import torch

    refs = np.load(path, mmap_mode='r')[:n]
    t = torch.from_numpy(np.asarray(refs))  # a view of the mapped pages, no copy
    times = []
    with torch.inference_mode():
        for k in range(repeats + 1):
            q = torch.from_numpy(np.ascontiguousarray(queries[k % len(queries)],
                                                      dtype=np.float16))
            t0 = time.perf_counter()
            sims = t @ q
            int(torch.argmax(sims))
            if k:  # the first run maps the pages in
                times.append((time.perf_counter() - t0) * 1e3)
    return summary(times)


def profile_match(matcher: Matcher, queries: np.ndarray) -> dict:
    """Median ms per query of each stage of ``matcher.match`` with an index (one thread).

    Stages: the unit query and its projection, the index's near search (its shortlist) and
    far search (the least similar references), reading the shortlist's rows, and the exact
    re-rank with the quality; ``match`` is the whole call.
    """
    index = matcher.index
    assert index is not None
    p = index.params
    units = np.stack([matcher.unit_query(x) for x in queries])
    projected = index._project(units)
    lists = [index.shortlists(u[None], p.shortlist, p.far)[0] for u in units]
    rows = matcher._rows
    stages: dict[str, Callable[[int], object]] = {
        'match': lambda i: matcher.match(queries[i]),
        'unit_query': lambda i: matcher.unit_query(queries[i]),
        'projection': lambda i: index._project(units[i:i + 1]),
        'near_search': lambda i: index.index.search(projected[i:i + 1], p.shortlist,
                                                    params=index._near),
        'far_search': lambda i: index.index.search(-projected[i:i + 1], p.far,
                                                   params=index._far),
        'read_rows': lambda i: rows.take(lists[i]),
        're_rank': lambda i: matcher._shortlist_candidates(units[i], lists[i], 1, None),
    }
    out = {}
    for name, f in stages.items():
        for i in range(min(5, len(queries))):
            f(i)
        times = []
        for i in range(len(queries)):
            t0 = time.perf_counter()
            f(i)
            times.append((time.perf_counter() - t0) * 1e3)
        out[name] = float(np.median(times))
    return out


def search_settings(index: ApproximateIndex, probe_fractions: Sequence[float],
                    ef_values: Sequence[int]) -> list[tuple[str, IndexParams, bool]]:
    """Return ``(label, params, is_default)`` of each search timed on ``index``.

    ``ivf``: its default probes and ``probe_fractions`` of its lists; ``hnsw``: its default
    candidate list and ``ef_values``.
    """
    p = index.params
    if index.kind == 'hnsw':
        default = p.ef_for(p.shortlist)
        return [(f'hnsw M{p.hnsw_m} ef {ef}', replace(p, ef_search=ef), ef == default)
                for ef in sorted({default, *ef_values})]
    lists = index.index.nlist
    return [(f'{index.kind} {probes}/{lists} lists', replace(p, probes=probes),
             probes == p.probes_for(lists, index.num_references))
            for probes in sorted({p.probes_for(lists, index.num_references), *(
                math.ceil(lists * f) for f in probe_fractions)})]


def bench_scale(workdir: str | Path, sizes: Sequence[int] = SIZES,
                kinds: Sequence[str] = ('ivf',), params: IndexParams | None = None,
                queries: int = QUERIES, window: int = WINDOW,
                probe_fractions: Sequence[float] = (), ef_values: Sequence[int] = (),
                log: Callable = print) -> dict:
    """Rows per size, index kind and search: build and size, ms per query, agreement.

    One index per size and kind, searched with its default settings and with those of
    :func:`search_settings`.
    """
    import torch

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    summer, winter = nordland(workdir / 'descriptors')
    picks = np.linspace(0, winter.shape[0] - 1, queries).astype(int)
    q = winter[picks].astype(np.float64)
    units = q / np.linalg.norm(q, axis=1, keepdims=True)
    path = workdir / 'scale_references.npy'
    free = os.statvfs(workdir)
    need = max(sizes) * summer.shape[1] * 2
    if free.f_bavail * free.f_frsize < need * 1.2:
        raise RuntimeError(f'{workdir}: {need / 2**30:.1f} GiB needed for the references')
    t0 = time.perf_counter()
    write_references(summer, max(sizes), path)
    log(f'scale: wrote {max(sizes)} references ({need / 2**30:.1f} GiB) in '
        f'{time.perf_counter() - t0:.0f} s')
    threads = torch.get_num_threads()
    rows_out = []
    try:
        for n in sizes:
            rows = FileRows(path, limit=n)
            torch.set_num_threads(threads)
            set_threads(0)
            t0 = time.perf_counter()
            exact_best, exact_quality = Matcher(rows, window, index='exact').match_batch(q)
            exact_batch_s = time.perf_counter() - t0
            torch.set_num_threads(1)
            exact = time_exact_scan(path, n, units, repeats=5 if n > 300_000 else 10)
            for kind in kinds:
                base = resident_mib()
                set_threads(0)
                index = ApproximateIndex.build(rows, kind, params)
                build_s = index.build_seconds
                lists = index.index.nlist if kind != 'hnsw' else 0
                for label, search, is_default in search_settings(index, probe_fractions,
                                                                 ef_values):
                    matcher = Matcher(rows, window, index=index, index_params=search)
                    set_threads(1)
                    for x in q[:5]:
                        matcher.match(x)
                    times, best, quality = [], np.empty(len(q), np.int64), np.empty(len(q))
                    for i, x in enumerate(q):
                        t1 = time.perf_counter()
                        best[i], quality[i] = matcher.match(x)
                        times.append((time.perf_counter() - t1) * 1e3)
                    same = best == exact_best
                    dq = np.abs(quality - exact_quality)[same]
                    row = {'references': n, 'dim': rows.dim, 'kind': kind, 'search': label,
                           'params': asdict(matcher.index.params), 'probes': search.probes,
                           'lists': lists, 'default': is_default,
                           'approx': summary(times), 'p95_ms': float(np.percentile(times, 95)),
                           'agreement': float(same.mean()),
                           'quality_abs_diff_median': float(np.median(dq)) if dq.size else None,
                           'quality_abs_diff_max': float(dq.max()) if dq.size else None,
                           'exact': exact, 'exact_batch_s': exact_batch_s,
                           'exact_best_real': float((exact_best < summer.shape[0]).mean()),
                           'exact_correct': float((np.abs(exact_best - picks) <= 10).mean()),
                           'approx_correct': float((np.abs(best - picks) <= 10).mean()),
                           'index_bytes': index.nbytes, 'rows_file_bytes': rows.file_bytes,
                           'build_s': build_s, 'resident_mib': resident_mib(),
                           'index_resident_mib': resident_mib() - base}
                    if is_default:
                        row['stages_ms'] = profile_match(matcher, q)
                    rows_out.append(row)
                    log(f'scale N={n}: {label} {row["approx"]["median_ms"]:.2f} ms (p95 '
                        f'{row["p95_ms"]:.2f}), agreement {row["agreement"]:.3f}, exact '
                        f'{exact["median_ms"]:.1f} ms, build {build_s:.0f} s, index '
                        f'{row["index_bytes"] / 2**20:.0f} MiB, RSS '
                        f'{row["resident_mib"]:.0f} MiB')
                    if 'stages_ms' in row:
                        log(f'scale N={n}: ms per stage (median) ' + ', '.join(
                            f'{k} {v:.2f}' for k, v in row['stages_ms'].items()))
                del index
            del rows
    finally:
        torch.set_num_threads(threads)
        path.unlink(missing_ok=True)
    return {'rows': rows_out, 'queries': int(len(q)), 'window': window}
