"""Single-frame matching: cosine distance, SeqSLAM-style normalisation and quality ratio.

Section 3 of the method. ``match`` is the plain per-call form; ``Matcher`` prepares the
references once (unit-norm float32 matrix) and is the fast path the nodes use. Both give the
same ``(best_index, quality)``; smaller quality means a more confident match. For large maps
``Matcher(index=...)`` searches an approximate index (:mod:`fmap_vpr.index`) and re-ranks
its shortlist exactly.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.index import (
    APPROXIMATE,
    ApproximateIndex,
    ArrayRows,
    FileRows,
    IndexParams,
    MaskedRows,
    resolve_kind,
)

OBS_THRESHOLD = 0.1
FLOOR = 0.001
_EPS = 1e-12
#: Rows per block of a :class:`StreamedRows` scan (55 MB of float32 at 3360 values).
STREAM_BLOCK = 4096
#: How a :class:`Matcher` may store its references.
STORES = ('float32', 'float16')
#: Similarities this close to the extreme are compared exactly (float64).
_TIE = 1e-5


@dataclass(frozen=True)
class PlaceMatch:
    """One candidate place of a query frame.

    ``reference_index`` is the row of the reference in the database, ``similarity`` the
    cosine similarity, ``quality`` the log-ratio quality (smaller = more confident),
    ``accepted`` whether quality <= the acceptance threshold and ``position`` the
    reference's (x, y, z) when the database has positions. ``reference_stamp`` (seconds,
    when the reference frame was recorded) and ``reference_frame`` (its index in the source
    sequence) let a pose graph find its keyframe. The matcher, the recogniser and the
    ``place_match`` topic codec all use this one type. ``session`` is the reference's
    teach run (its place in :attr:`fmap_vpr.database.ReferenceDatabase.session_names`).
    """

    reference_index: int
    similarity: float
    quality: float
    accepted: bool = False
    position: tuple[float, float, float] | None = None
    reference_stamp: float | None = None
    reference_frame: int | None = None
    session: int | None = None


def normalise_distances(d: np.ndarray, obs_threshold: float = OBS_THRESHOLD) -> np.ndarray:
    """Map cosine distances to scores O in [0.001, 0.999], 0.999 for the best.

    ``O = (max(d) - d) / (max(d) - min(d)) - 0.001``; scores below ``obs_threshold`` become
    0.001 (reference implementation). If all distances are equal (one reference, or no
    reference stands out) every score is the floor 0.001, so the quality is 1: a match
    that carries no information is never accepted below a threshold of 1.
    """
    d = np.asarray(d, dtype=np.float64)
    lo, hi = d.min(), d.max()
    if hi - lo <= 0:
        return np.full(d.shape, FLOOR)
    o: np.ndarray = (hi - d) / (hi - lo) - FLOOR
    o[o < obs_threshold] = FLOOR
    return o


def quality_at(o: np.ndarray, best: int, window: int) -> float:
    """Quality of candidate ``best``: log(O[best]) / log(max O outside best +- window).

    When no reference lies outside the window the competitor is the floor score 0.001.
    """
    n = o.shape[0]
    lo, hi = max(0, best - window), min(n, best + window + 1)
    outside = max(o[:lo].max(initial=FLOOR), o[hi:].max(initial=FLOOR))
    return float(np.log(o[best]) / np.log(outside))


def check_finite(values: np.ndarray, what: str) -> np.ndarray:
    """Return ``values``; raise FmapVprError if any is NaN or infinite (named ``what``)."""
    if not np.isfinite(values).all():
        bad = int(np.size(values) - np.isfinite(values).sum())
        raise FmapVprError(f'{what} hold {bad} NaN/inf values (a broken network, weights '
                           'or input): refusing to match them')
    return values


def cosine_distances(query: ArrayLike, references: ArrayLike) -> np.ndarray:
    """Return 1 - cosine similarity between one query (D,) and references (N, D)."""
    q = check_finite(np.asarray(query, dtype=np.float64), 'the query descriptor')
    r = check_finite(np.asarray(references, dtype=np.float64), 'the reference descriptors')
    if r.ndim != 2 or r.shape[0] < 1 or q.shape != r.shape[1:]:
        raise FmapVprError(f'query {q.shape} and references {r.shape} must be (D,) and '
                           '(N >= 1, D)')
    sims = r @ q / (np.maximum(np.linalg.norm(r, axis=1), _EPS)
                    * max(np.linalg.norm(q), _EPS))
    distances: np.ndarray = 1.0 - sims
    return distances


def match(query_descriptor: ArrayLike, reference_descriptors: ArrayLike, window: int,
          obs_threshold: float = OBS_THRESHOLD) -> tuple[int, float]:
    """Match one flattened query descriptor (D,) against references (N, D).

    Returns ``(best_index, quality)``; quality <= threshold means the match is accepted.
    """
    window = _check_window(window)
    d = cosine_distances(query_descriptor, reference_descriptors)
    o = normalise_distances(d, obs_threshold)
    best = int(np.argmax(o))
    return best, quality_at(o, best, window)


def ratio_quality(s_idx: float, s_out: float | None, s_min: float, s_max: float,
                  obs_threshold: float = OBS_THRESHOLD) -> float:
    """Quality from the four similarities it depends on (None: no reference outside).

    ``s_idx`` the candidate's, ``s_out`` the best outside its window, ``s_min`` / ``s_max``
    the lowest and highest of all: :func:`normalise_distances` and :func:`quality_at` of
    just these values.
    """
    if s_max - s_min <= 0:
        return 1.0
    o_idx = (s_idx - s_min) / (s_max - s_min) - FLOOR
    o_idx = o_idx if o_idx >= obs_threshold else FLOOR
    o_out = FLOOR
    if s_out is not None:
        o_out = (s_out - s_min) / (s_max - s_min) - FLOOR
        o_out = o_out if o_out >= obs_threshold else FLOOR
    return float(np.log(o_idx) / np.log(o_out))


def _check_window(window: int) -> int:
    window = int(window)
    if window < 0:
        raise FmapVprError(f'window must be >= 0, got {window}')
    return window


def unit_references(references: np.ndarray, store: str = 'float32') -> np.ndarray:
    """Return the (N, D) float32 ``references`` scaled to unit norm, stored as ``store``.

    Refuses non-finite values. Norms accumulated in float64: a float32 sum of squares
    overflows above ~1e19.
    """
    check_finite(references, 'the reference descriptors')
    norms = np.sqrt(np.einsum('ij,ij->i', references, references, dtype=np.float64))
    inverse = (1.0 / np.maximum(norms, _EPS)).astype(np.float32)[:, None]
    return np.ascontiguousarray(references * inverse, dtype=store)


class StreamedRows:
    """The unit references of :class:`~fmap_vpr.index.MaskedRows`, made block by block.

    For an exact :class:`Matcher` over a memory-mapped database (offline passes such as
    the calibration's): each scan reads the masked rows in blocks of :data:`STREAM_BLOCK`
    and normalises them as the in-memory matcher does (:func:`unit_references`, float32),
    so its similarities are those of the in-memory matcher and no copy of the map is held.
    """

    def __init__(self, source: MaskedRows) -> None:
        """Wrap ``source`` (flattened, not yet normalised rows)."""
        self.source = source

    def __len__(self) -> int:
        """Return N."""
        return len(self.source)

    @property
    def dim(self) -> int:
        """Return D."""
        return self.source.dim

    @property
    def nbytes(self) -> int:
        """Return the bytes held in memory (none: the rows stay in the file)."""
        return 0

    def take(self, ids: np.ndarray) -> np.ndarray:
        """Return the unit float32 rows ``ids``."""
        return unit_references(self.source.take(np.asarray(ids, dtype=np.int64)))

    def blocks(self, size: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(start, unit float32 rows)`` blocks in order."""
        for start, block in self.source.blocks(size or STREAM_BLOCK):
            yield start, unit_references(block)


class Matcher:
    """Prepared reference set for repeated matching (the fast path).

    ``store`` is how the unit-norm references are kept: ``float32`` (default) or
    ``float16`` (half the memory; similarities lose about 3 decimal digits, see
    docs/benchmarks.md for the effect on recall). The few similarities a quality needs are
    always recomputed exactly (float64) from the stored rows. ``segments`` (N,) labels runs
    of rows that are one traverse (a database's sessions): the window around a candidate
    never reaches into another run, whose rows are other drives, not neighbours.

    ``index`` is how a query finds its candidates: ``exact`` scans every reference,
    ``ivf`` (an inverted file) and ``hnsw`` (a neighbour graph) search an approximate index
    (:mod:`fmap_vpr.index`, ``index_params``) and re-rank its shortlist exactly, ``auto``
    (default) scans exactly while the map is small enough for a camera frame
    (:data:`fmap_vpr.index.AUTO_EXACT_MAX_VALUES`). A built
    :class:`~fmap_vpr.index.ApproximateIndex` may be given instead, and the references as
    the :class:`~fmap_vpr.index.FileRows` it was stored with (large maps stay on disk), or
    as :class:`StreamedRows` (an exact scan read block by block from a memory-mapped map).
    """

    def __init__(self, reference_descriptors: ArrayLike | FileRows | StreamedRows, window: int,
                 obs_threshold: float = OBS_THRESHOLD, store: str = 'float32',
                 segments: ArrayLike | None = None, index: str | ApproximateIndex = 'auto',
                 index_params: IndexParams | None = None) -> None:
        """Store unit-norm references (N, D) once; build or take the index."""
        if store not in STORES:
            raise FmapVprError(f'store must be one of {", ".join(STORES)}, got {store!r}')
        self.window = _check_window(window)
        self.obs_threshold = float(obs_threshold)
        self.store = store
        self._torch_refs = None
        self._index: ApproximateIndex | None = None
        if isinstance(reference_descriptors, FileRows | StreamedRows):  # read as needed
            self._refs = None
            self._rows: ArrayRows | FileRows | StreamedRows = reference_descriptors
        else:
            refs = np.asarray(reference_descriptors, dtype=np.float32)
            if refs.ndim != 2 or refs.shape[0] < 1:
                raise FmapVprError(f'reference descriptors must be (N, D) with N >= 1, '
                                   f'got {refs.shape}')
            self._refs = unit_references(refs, store)
            self._rows = ArrayRows(self._refs)
            if store == 'float16':  # numpy has no fast float16 product: torch's (its import)
                import torch

                self._torch_refs = torch.from_numpy(self._refs)
        n, dim = len(self._rows), self._rows.dim
        self._bounds = segment_bounds(segments, n)
        if isinstance(index, ApproximateIndex):
            if (index.num_references, index.dim) != (n, dim):
                raise FmapVprError(f'the index is over ({index.num_references}, {index.dim}) '
                                   f'references, not ({n}, {dim})')
            self._index = index
        elif resolve_kind(index, n, dim) in APPROXIMATE:
            if isinstance(self._rows, StreamedRows):
                raise FmapVprError("streamed references are scanned exactly (index='exact'); "
                                   'an index needs their unit rows (pipeline.build_matcher)')
            self._index = ApproximateIndex.build(self._rows, resolve_kind(index, n, dim),
                                                 index_params)
        if self._index is not None:
            params = index_params or self._index.params
            # A shortlist longer than the window always holds a reference outside it.
            shortlist = max(params.shortlist, 2 * self.window + 32)
            self._index = self._index.with_params(replace(params, shortlist=shortlist))

    @property
    def index_kind(self) -> str:
        """Return the search in use: ``exact``, or the approximate index's kind."""
        return 'exact' if self._index is None else self._index.kind

    @property
    def index(self) -> ApproximateIndex | None:
        """Return the approximate index (None for the exact scan)."""
        return self._index

    @property
    def rows(self) -> ArrayRows | FileRows | StreamedRows:
        """Return the stored unit references (in memory or read from their file)."""
        return self._rows

    def restricted(self, rows: ArrayLike, segments: ArrayLike | None = None) -> Matcher:
        """Return a matcher over the references ``rows`` only (sorted indices), sharing dtype.

        The prior-gated search: candidates' ``reference_index`` are positions in ``rows``.
        ``segments`` labels the rows' runs (e.g. session, and a new label at every gap in
        ``rows``), so that the window stays within one stretch of one traverse.
        """
        rows = np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or rows.size < 1:
            raise FmapVprError('a restricted search needs at least one reference row')
        view = object.__new__(Matcher)
        # Exact over the rows (read from disk when the map's rows are), whatever the index.
        view._refs = np.ascontiguousarray(self._rows.take(rows))
        view._rows, view._index = ArrayRows(view._refs), None
        view.store = str(view._refs.dtype)
        view._torch_refs = None
        if view.store == 'float16':
            import torch

            view._torch_refs = torch.from_numpy(view._refs)
        view.window, view.obs_threshold = self.window, self.obs_threshold
        view._bounds = segment_bounds(segments, rows.size)
        return view

    @property
    def nbytes(self) -> int:
        """Return the memory the stored references take (not the index's)."""
        return int(self._rows.nbytes)

    def _similarities(self, units: np.ndarray) -> np.ndarray:
        """Return float32 similarities: (N,) of one unit query, (M, N) of a batch."""
        if self._refs is None:  # rows on disk: read block by block
            q = units.astype(np.float32)
            out = np.empty((len(self),) if q.ndim == 1 else (q.shape[0], len(self)),
                           dtype=np.float32)
            for start, block in self._rows.blocks():
                b = block.astype(np.float32)
                out[..., start:start + b.shape[0]] = b @ q if q.ndim == 1 else q @ b.T
            return out
        if self._torch_refs is None:
            q = units.astype(np.float32)
            return self._refs @ q if q.ndim == 1 else q @ self._refs.T
        import torch

        t = torch.from_numpy(np.ascontiguousarray(units, dtype=np.float16))
        with torch.inference_mode():
            sims = self._torch_refs @ t if t.ndim == 1 else t @ self._torch_refs.T
        out = sims.float().numpy()
        return out

    def __len__(self) -> int:
        """Return the number of references."""
        return len(self._rows)

    @property
    def dim(self) -> int:
        """Return the descriptor length D."""
        return self._rows.dim

    def similarities(self, query_descriptor: ArrayLike) -> np.ndarray:
        """Return cosine similarities (N,) of one query to every reference.

        Always all of them (an exact scan, also with an approximate index).
        """
        return self._prepare(query_descriptor)[1]

    def scores(self, query_descriptor: ArrayLike) -> np.ndarray:
        """Return the normalised scores O (N,) of one query (0.999 = best)."""
        return normalise_distances(1.0 - self.similarities(query_descriptor),
                                   self.obs_threshold)

    def unit_query(self, query_descriptor: ArrayLike) -> np.ndarray:
        """Return the query as a unit float64 vector (checked)."""
        q = np.asarray(query_descriptor, dtype=np.float64).ravel()
        if q.shape[0] != self.dim:
            raise FmapVprError(f'query has {q.shape[0]} values, references have {self.dim}')
        check_finite(q, 'the query descriptor')
        return q / max(float(np.linalg.norm(q)), _EPS)

    def _prepare(self, query_descriptor: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        q64 = self.unit_query(query_descriptor)
        return q64, self._similarities(q64)

    def _exact(self, index: int, q64: np.ndarray) -> float:
        return float(self._rows.take(np.array([index]))[0].astype(np.float64) @ q64)

    def _extreme(self, sims: np.ndarray, q64: np.ndarray, largest: bool,
                 offset: int = 0) -> int:
        """Index of the largest (smallest) similarity; near-ties are decided exactly.

        The float32 similarities of one matrix product and of another (one query or a
        batch) may differ in their last bits; the references within ``_TIE`` of the
        extreme are compared in float64 (lowest index on exact ties), so every path of the
        matcher picks the same reference.
        """
        if largest:
            near = np.flatnonzero(sims >= sims.max() - _TIE)
        else:
            near = np.flatnonzero(sims <= sims.min() + _TIE)
        if near.size == 1:
            return int(near[0]) + offset
        exact = self._rows.take(near + offset).astype(np.float64) @ q64
        return int(near[np.argmax(exact) if largest else np.argmin(exact)]) + offset

    def _quality(self, q64: np.ndarray, sims: np.ndarray, idx: int, s_min: float,
                 s_max: float) -> float:
        """Quality of reference ``idx``; the few similarities it needs are exact (float64).

        O is a decreasing function of d = 1 - s, so only the candidate, the least similar
        reference, the most similar one and the most similar one outside the window need
        normalising.
        """
        first, end = ((0, sims.shape[0]) if self._bounds is None
                      else (int(self._bounds[0][idx]), int(self._bounds[1][idx])))
        lo, hi = max(first, idx - self.window), min(end, idx + self.window + 1)
        best_out = [self._extreme(part, q64, True, start)
                    for part, start in ((sims[:lo], 0), (sims[hi:], hi)) if part.size]
        s_out = max(self._exact(j, q64) for j in best_out) if best_out else None
        return ratio_quality(self._exact(idx, q64), s_out, s_min, s_max, self.obs_threshold)

    def _match_sims(self, q64: np.ndarray, sims: np.ndarray) -> tuple[int, float]:
        best = self._extreme(sims, q64, True)
        s_min = self._exact(self._extreme(sims, q64, False), q64)
        return best, self._quality(q64, sims, best, s_min, self._exact(best, q64))

    def match(self, query_descriptor: ArrayLike) -> tuple[int, float]:
        """Return ``(best_index, quality)`` for one flattened query descriptor."""
        if self._index is not None:
            top = self.candidates(query_descriptor, 1)[0]
            return top.reference_index, top.quality
        q64, sims = self._prepare(query_descriptor)
        return self._match_sims(q64, sims)

    def candidates(self, query_descriptor: ArrayLike, top_k: int = 5,
                   threshold: float | None = None,
                   distinct: int | Distinct | None = None) -> list[PlaceMatch]:
        """Return the ``top_k`` best references, best first, each with its own quality.

        A candidate's quality is its score's log ratio to the best score outside its own
        window; candidate 0 equals :meth:`match`. With ``threshold``, a candidate is
        accepted when its quality is at most that. With ``distinct`` (references, or a
        :class:`Distinct`), the candidates are distinct places: none lies within
        ``distinct`` of a better one (:func:`distinct_top`). With an approximate index the
        candidates are the exact ranking of its shortlist.
        """
        if self._index is not None:
            q64 = self.unit_query(query_descriptor)
            p = self._index.params
            ids = self._index.shortlists(q64[None], p.shortlist, p.far)[0]
            return self._shortlist_candidates(q64, ids, top_k, threshold, distinct)
        q64, sims = self._prepare(query_descriptor)
        return self._candidates_from(q64, sims, top_k, threshold, distinct)

    def _candidates_from(self, q64: np.ndarray, sims: np.ndarray, top_k: int = 5,
                         threshold: float | None = None,
                         distinct: int | Distinct | None = None) -> list[PlaceMatch]:
        """:meth:`candidates` of a prepared query (unit float64) and its similarities."""
        s_min = self._exact(self._extreme(sims, q64, False), q64)
        best = self._extreme(sims, q64, True)
        s_max = self._exact(best, q64)
        if distinct is not None:
            top = distinct_top(sims, top_k, distinct, first=best)
        else:
            k = max(1, min(int(top_k), sims.shape[0]))
            top = np.argpartition(-sims, k - 1)[:k] if k < sims.shape[0] else np.arange(k)
            top = top[np.lexsort((top, -sims[top]))]
            top = np.concatenate([[best], top[top != best]])[:k]  # the exact best first
        out = []
        for i in top:
            quality = self._quality(q64, sims, int(i), s_min, s_max)
            out.append(PlaceMatch(int(i), float(sims[i]), quality,
                                  threshold is not None and quality <= threshold))
        return out

    def _shortlist_candidates(self, q64: np.ndarray, ids: np.ndarray, top_k: int,
                              threshold: float | None,
                              distinct: int | Distinct | None = None) -> list[PlaceMatch]:
        """Candidates among the sorted references ``ids``, their similarities exact."""
        # einsum, not BLAS: a BLAS thread pool beside FAISS's waits on busy cores.
        sims = np.einsum('ij,j->i', self._rows.take(ids).astype(np.float64), q64)
        s_min, s_max = float(sims.min()), float(sims.max())
        order = np.lexsort((ids, -sims))  # best first, the lower index on exact ties
        if distinct is not None:  # the same suppression as distinct_top, over the shortlist
            order = order[greedy_distinct(ids[order], top_k, distinct)]
        out = []
        for pos in order[:max(1, int(top_k))]:
            i = int(ids[pos])
            outside = np.abs(ids - i) > self.window
            if self._bounds is not None:  # nor in another run of the references
                outside |= (ids < self._bounds[0][i]) | (ids >= self._bounds[1][i])
            s_out = float(sims[outside].max()) if outside.any() else None
            quality = ratio_quality(float(sims[pos]), s_out, s_min, s_max, self.obs_threshold)
            out.append(PlaceMatch(i, float(sims[pos]), quality,
                                  threshold is not None and quality <= threshold))
        return out

    def match_batch(self, query_descriptors: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Match (M, D) queries; returns best indices (M,) and qualities (M,).

        One matrix product for all queries (one index search with an approximate index);
        each result equals :meth:`match` of that query.
        """
        if self._index is not None:
            units = self._unit_queries(query_descriptors)
            best = np.empty(units.shape[0], dtype=np.int64)
            quality = np.empty(units.shape[0], dtype=np.float64)
            p = self._index.params
            for start in range(0, units.shape[0], 256):
                part = units[start:start + 256]
                for i, ids in enumerate(self._index.shortlists(part, p.shortlist, p.far)):
                    top = self._shortlist_candidates(part[i], ids, 1, None)[0]
                    best[start + i], quality[start + i] = top.reference_index, top.quality
            return best, quality
        units, sims = self.batch_similarities(query_descriptors)
        return self.match_similarities(units, sims)

    def _unit_queries(self, query_descriptors: ArrayLike) -> np.ndarray:
        queries = np.asarray(query_descriptors, dtype=np.float64)
        if queries.ndim != 2 or queries.shape[1] != self.dim:
            raise FmapVprError(f'queries must be (M, {self.dim}), got {queries.shape}')
        check_finite(queries, 'the query descriptors')
        units: np.ndarray = queries / np.maximum(np.linalg.norm(queries, axis=1, keepdims=True),
                                                 _EPS)
        return units

    def batch_similarities(self, query_descriptors: ArrayLike
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Return unit float64 queries (M, D) and their similarities (M, N), chunked."""
        units = self._unit_queries(query_descriptors)
        sims = np.empty((units.shape[0], len(self)), dtype=np.float32)
        for start in range(0, units.shape[0], 256):
            sims[start:start + 256] = self._similarities(units[start:start + 256])
        return units, sims

    def match_similarities(self, units: np.ndarray, sims: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Best indices and qualities from unit queries (M, D) and similarities (M, N)."""
        best = np.empty(units.shape[0], dtype=np.int64)
        quality = np.empty(units.shape[0], dtype=np.float64)
        for i in range(units.shape[0]):
            best[i], quality[i] = self._match_sims(units[i], sims[i])
        return best, quality

    def similarity_matrix(self, query_descriptors: ArrayLike) -> np.ndarray:
        """Return S (N references x M queries) of cosine similarities (higher = closer)."""
        return self.batch_similarities(query_descriptors)[1].T

    def topk_batch(self, query_descriptors: ArrayLike, k: int) -> np.ndarray:
        """Return (M, k) indices of the k most similar references per query, best first."""
        return topk_rows(self.batch_similarities(query_descriptors)[1], k)


def segment_bounds(segments: ArrayLike | None, n: int
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """Return per row the first row and the end (exclusive) of its run of equal labels.

    None for no labels or a single run (the window is then clipped at the ends only).
    """
    if segments is None:
        return None
    labels = np.asarray(segments).ravel()
    if labels.shape[0] != n:
        raise FmapVprError(f'segments must label all {n} references, got {labels.shape[0]}')
    change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    if change.size == 0:
        return None
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [n]])
    run = np.repeat(np.arange(starts.size), ends - starts)
    return starts[run], ends[run]


def topk_rows(sims: np.ndarray, k: int) -> np.ndarray:
    """Return the indices (M, k) of the k largest entries of each row, largest first.

    Ties go to the lower index (a stable order).
    """
    k = min(int(k), sims.shape[1])
    if k < sims.shape[1]:
        part = np.argpartition(-sims, k - 1, axis=1)[:, :k]
    else:
        part = np.tile(np.arange(k), (sims.shape[0], 1))
    vals = np.take_along_axis(sims, part, axis=1)
    order = np.lexsort((part, -vals), axis=1)
    return np.take_along_axis(part, order, axis=1)


@dataclass(frozen=True)
class Distinct:
    """How far apart distinct candidates lie (rows, and metres with positions).

    More than ``rows`` references, and with ``positions`` (N, 2 or 3; metres) more than
    ``metres`` from every better candidate. Rows alone tell neighbouring frames of one
    pass apart; metres also merge a place the reference route passed twice (a loop) or
    stood at (a stop longer than the window).
    """

    rows: int
    positions: np.ndarray | None = None
    metres: float = 0.0

    def __post_init__(self) -> None:
        """Refuse a negative radius."""
        if not (self.rows >= 0 and self.metres >= 0):
            raise FmapVprError('distinct radii must be >= 0')

    @property
    def uses_positions(self) -> bool:
        """Return True when candidates are also kept apart in metres."""
        return self.positions is not None and self.metres > 0

    def take(self, rows: ArrayLike) -> Distinct:
        """Return the same radii over the references ``rows`` (a restricted search)."""
        if not self.uses_positions:
            return self
        return replace(self, positions=np.asarray(self.positions)[np.asarray(rows)])


def as_distinct(radius: int | Distinct) -> Distinct:
    """Return ``radius`` (references, or a :class:`Distinct`) as a :class:`Distinct`."""
    return radius if isinstance(radius, Distinct) else Distinct(max(0, int(radius)))


def distinct_top(scores: np.ndarray, k: int, radius: int | Distinct, first: int | None = None
                 ) -> np.ndarray:
    """Return up to ``k`` indices of the highest ``scores``, no two within ``radius``.

    ``radius``: references (rows), or a :class:`Distinct` (rows and metres). Greedy
    suppression (non-maximum suppression along the route): the best index is taken
    (``first`` when given, e.g. an exactly compared best), then each next-best index that
    lies more than ``radius`` from every one taken; ties go to the lower index. With rows
    alone only the ``k (2 radius + 1)`` highest scores can be taken, so only those are
    sorted; with metres the pool doubles until ``k`` are found or every index was seen.
    """
    scores = np.asarray(scores)
    n = scores.shape[0]
    spec = as_distinct(radius)
    k = max(1, min(int(k), n))
    pool = min(n, k * (2 * spec.rows + 1) + (first is not None))
    while True:
        # the pool's lowest score with every index tied at it: ties go to the lower index
        part = (np.flatnonzero(scores >= np.partition(scores, n - pool)[n - pool])
                if pool < n else np.arange(n))
        order = part[np.lexsort((part, -scores[part]))]
        if first is not None:
            order = np.concatenate([[int(first)], order[order != first]])
        taken: np.ndarray = order[greedy_distinct(order, k, spec)].astype(np.int64)
        if taken.size == k or pool >= n:
            return taken
        pool = min(n, 2 * pool)


def greedy_distinct(ranked: np.ndarray, k: int, radius: int | Distinct) -> np.ndarray:
    """Positions in ``ranked`` (reference indices, best first) of the distinct places taken.

    Each index is taken when it lies more than ``radius`` (references, or a
    :class:`Distinct`) from every one taken before, up to ``k`` of them: the suppression of
    :func:`distinct_top` on a ranking made elsewhere (an approximate index's shortlist).
    """
    spec = as_distinct(radius)
    points = spec.positions if spec.uses_positions else None  # rows read as needed
    limit = spec.metres ** 2
    taken: list[int] = []
    positions: list[int] = []
    for pos, i in enumerate(np.asarray(ranked, dtype=np.int64)):
        i = int(i)
        if any(abs(i - j) <= spec.rows for j in taken):
            continue
        if points is not None:
            here = np.asarray(points[i], dtype=np.float64)
            if any(float(((here - points[j]) ** 2).sum()) <= limit for j in taken):
                continue
        taken.append(i)
        positions.append(pos)
        if len(taken) == max(1, int(k)):
            break
    return np.asarray(positions, dtype=np.int64)
