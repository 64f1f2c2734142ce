"""Sequence matching over an approximate index: lines scored only where a shortlist points.

:class:`~fmap_vpr.sequence.SequenceMatcher` contrast-normalises every frame's distances to
all N references and scores a line ending at each of them: an exact scan per frame, which a
large map cannot afford. :class:`IndexedSequenceMatcher` does the same arithmetic on a sparse
difference matrix:

1. each frame's unit query is kept (``length x D`` values, not ``length x N``) with its
   **anchors**: the index's shortlist of that frame (its ``shortlist`` most similar
   references, :meth:`fmap_vpr.index.ApproximateIndex.search`);
2. the **ends** scored are the references whose line passes anchors of two buffered
   frames (``a + round(v f_k)`` for anchor ``a`` of the frame ``f_k`` frames back and each
   velocity pattern), or one of the newest frame's :data:`NEWEST_ENDS` most similar
   anchors (every anchor while it is the only frame), at most :data:`MAX_ENDS`; and
   :data:`SAMPLE_BLOCKS` blocks of :data:`SAMPLE_SPAN` consecutive ends spread over the map
   (moved one reference per frame, so that their older frames' rows stay computed);
3. for each buffered frame only the rows those lines read, and their contrast windows
   (``+- contrast_window // 2``), get an exact similarity (rows already computed for a
   frame are kept while its lines still need them), and the local contrast normalisation
   is computed there, as :class:`~fmap_vpr.sequence.LocalContrast` does on the whole vector;
4. the candidates and their quality are those of
   :func:`~fmap_vpr.sequence.sequence_candidates` over the scored ends, with the extremes
   of the ends not scored estimated from the sample blocks (:func:`sparse_candidates`):
   the worst tops the min-max normalisation, the best competes as the best outside the
   window.

Where the ends cover every reference (an index whose shortlist holds them all) the result is
the exhaustive matcher's. Otherwise the best end is the method's whenever its line passes
the anchors, and the quality rests on estimated extremes: docs/large_maps.md has the
measured agreement with the exhaustive matcher.

The per-frame mean of the contrast-normalised vector (over all N references) is not known
from a shortlist; it is a constant per frame that changes neither the ranking nor the
quality of a frame, so it is left out (the scores differ from the exhaustive ones by a
per-frame constant). Without contrast normalisation the mean distance is exact (the query's
product with the mean reference).

A prior gate (``rows``) of at most :data:`GATE_EXACT` references scores every allowed end,
so the gated result is the exhaustive gated one; a wider gate keeps the ends among ``rows``.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
from numpy.typing import ArrayLike

from fmap_vpr.errors import FmapVprError
from fmap_vpr.matching import (
    FLOOR,
    Distinct,
    Matcher,
    PlaceMatch,
    greedy_distinct,
    normalise_distances,
)
from fmap_vpr.sequence import (
    BUFFER_DTYPE,
    RESET_POOR_QUALITY,
    SequenceMatcher,
    SequenceParams,
    SequenceResult,
    frame_offsets,
)

#: A prior gate of at most this many references: every allowed end is scored (exact).
GATE_EXACT = 4096
#: Ends scored per frame from the shortlists, at most (those whose lines pass most anchors).
MAX_ENDS = 1024
#: The newest frame's most similar anchors that are ends even when no other frame's anchor
#: lies on their lines (the place the frame alone points to).
NEWEST_ENDS = 8
#: Sample blocks of consecutive ends, moved one reference per frame (so that their older
#: frames' rows stay computed), whose line sums estimate the extremes of the unscored ends.
SAMPLE_BLOCKS, SAMPLE_SPAN = 24, 16
#: Rounding error of a float32 similarity: a window whose distances spread less is flat
#: (identical references, e.g. a vehicle standing still, differ only by it).
_NOISE = 1e-6
#: Rows converted to float32 at a time for a product (about 3 MB: stays in the cache).
PRODUCT_CHUNK = 256
_EMPTY_ROWS = np.empty(0, dtype=np.int64)
_EMPTY_VALUES = np.empty(0, dtype=np.float64)


def as_float32(rows: np.ndarray) -> np.ndarray:
    """Return ``rows`` as float32; float16 through torch (numpy's conversion is 10x slower)."""
    if rows.dtype != np.float16:
        return np.asarray(rows, dtype=np.float32)
    import torch

    return torch.from_numpy(np.ascontiguousarray(rows)).float().numpy()


def spread_rows(rows: np.ndarray, offsets: np.ndarray, n: int) -> np.ndarray:
    """Return the sorted unique ``rows[i] + offsets[j]`` within ``[0, n)``.

    ``rows`` sorted unique. Offsets forming a run of consecutive integers (the velocity
    patterns' advances of one frame, a contrast window) make a union of intervals, merged
    without sorting; other offsets go through :func:`numpy.unique`.
    """
    offsets = np.unique(np.asarray(offsets, dtype=np.int64))
    if rows.size == 0 or offsets.size == 0:
        return _EMPTY_ROWS
    lo_off, hi_off = int(offsets[0]), int(offsets[-1])
    if hi_off - lo_off + 1 != offsets.size:
        out = np.unique((rows[:, None] + offsets[None, :]).ravel())
        return out[(out >= 0) & (out < n)]
    lo = np.maximum(rows + lo_off, 0)
    hi = np.minimum(rows + hi_off, n - 1)
    inside = lo <= hi
    lo, hi = lo[inside], hi[inside]
    if lo.size == 0:
        return _EMPTY_ROWS
    # rows sorted: lo and hi never decrease, so an interval starting past the end of the
    # one before it begins a new run, and a run ends at its last interval's end
    first = np.flatnonzero(np.r_[True, lo[1:] > hi[:-1] + 1])
    starts, stops = lo[first], hi[np.r_[first[1:] - 1, lo.size - 1]]
    lengths = stops - starts + 1
    steps = np.ones(int(lengths.sum()), dtype=np.int64)
    steps[0] = starts[0]
    steps[np.cumsum(lengths)[:-1]] = starts[1:] - stops[:-1]
    return np.cumsum(steps)


def sparse_candidates(ends: np.ndarray, scores: np.ndarray, similarities: np.ndarray,
                      window: int, obs_threshold: float, top_k: int = 5,
                      threshold: float | None = None, distinct: int | Distinct | None = None,
                      bulk: tuple[float, float] | None = None) -> list[PlaceMatch]:
    """:func:`~fmap_vpr.sequence.sequence_candidates` over the scored ``ends`` only.

    ``ends`` (sorted reference indices), their ``scores`` (+inf: no line fits) and the
    current frame's ``similarities`` at them. Ends not scored count as invalid (the floor),
    unless ``bulk`` gives the expected (best, worst) scores of the ends not scored: the
    worst then tops the min-max normalisation when above the scored ones, and the best
    competes as the best outside a candidate's window when better than the scored ones.
    """
    finite = np.isfinite(scores)
    if not finite.any():
        return []
    e, s, sim = ends[finite], scores[finite], similarities[finite]
    lo, hi = float(s.min()), float(s.max())
    o_bulk = FLOOR
    if bulk is not None:
        hi = max(hi, bulk[1])
        if hi > lo:  # the unscored ends' best, normalised as the others
            o_bulk = (hi - max(bulk[0], lo)) / (hi - lo) - FLOOR
            o_bulk = o_bulk if o_bulk >= obs_threshold else FLOOR
    o = normalise_distances(np.append(s, hi), obs_threshold)[:-1]
    order = np.lexsort((e, s))  # best first, the lower index on ties
    if distinct is not None:
        order = order[greedy_distinct(e[order], top_k, distinct)]
    out = []
    for pos in order[:max(1, int(top_k))]:
        j = int(e[pos])
        outside = o[np.abs(e - j) > window]
        o_out = max(float(outside.max(initial=FLOOR)), o_bulk)
        quality = float(np.log(o[pos]) / np.log(o_out))
        out.append(PlaceMatch(j, float(sim[pos]), quality,
                              threshold is not None and quality <= threshold))
    return out


class IndexedSequenceMatcher(SequenceMatcher):
    """Online sequence matching that reads only the references a shortlist points to.

    The same API as :class:`~fmap_vpr.sequence.SequenceMatcher` for descriptors
    (:meth:`match`); built by :meth:`SequenceMatcher.from_matcher` for a matcher with an
    approximate index. Memory: ``length`` queries and their anchors, and the exact distances
    the current lines need (a few thousand per frame), never ``length x N``.
    """

    def __init__(self, matcher: Matcher, params: SequenceParams | None = None,
                 anchors: int | None = None) -> None:
        """Wrap ``matcher`` (which must have an approximate index).

        ``anchors``: shortlist length per frame (default: the index's ``shortlist``).
        """
        if matcher.index is None:
            raise FmapVprError('IndexedSequenceMatcher needs a matcher with an approximate '
                               'index (use SequenceMatcher for the exact scan)')
        super().__init__(len(matcher), matcher.window, params, matcher.obs_threshold, matcher)
        length = self.params.length
        self._index = matcher.index
        self._source: Matcher = matcher  # typed: the base class's matcher is optional
        self.anchors = int(anchors or matcher.index.params.shortlist)
        if self.anchors < 1:
            raise FmapVprError(f'anchors must be >= 1, got {anchors}')
        self._queries = np.zeros((length, matcher.dim), dtype=np.float32)
        self._anchors: list[np.ndarray] = [_EMPTY_ROWS] * length
        # Per slot: sorted rows with an exact distance to that frame's query, and the values.
        self._known: list[tuple[np.ndarray, np.ndarray]] = [(_EMPTY_ROWS, _EMPTY_VALUES)] * length
        self._centres = np.zeros(length)
        self._mean_row: np.ndarray | None = None
        self._rng = np.random.default_rng(0)
        self._chunk = np.empty((PRODUCT_CHUNK, matcher.dim), dtype=np.float32)
        self._samples = self._draw_samples(SAMPLE_BLOCKS)
        self._leading = _EMPTY_ROWS  # the newest frame's NEWEST_ENDS best anchors
        #: Ends scored and exact similarities computed in the last frame (diagnostics).
        self.last_ends = 0
        self.last_computed = 0

    def _new_buffer(self) -> np.ndarray:
        """No ``length x N`` buffer: the sparse state is kept per slot."""
        return np.zeros((0, 0), dtype=BUFFER_DTYPE)

    @property
    def buffer_nbytes(self) -> int:
        """Return the bytes of the buffered queries, anchors and exact distances."""
        known = sum(r.nbytes + d.nbytes for r, d in self._known)
        return int(self._queries.nbytes + known + sum(a.nbytes for a in self._anchors))

    def update(self, distances: ArrayLike, stamp: float, top_k: int = 5,
               threshold: float | None = None, distinct: int | Distinct | None = None,
               rows: ArrayLike | None = None) -> SequenceResult:
        """Refuse full distance vectors: this matcher takes descriptors (:meth:`match`)."""
        raise FmapVprError('an indexed sequence matcher matches descriptors (match()); use '
                           'SequenceMatcher for full distance vectors')

    def match(self, query_descriptor: ArrayLike, stamp: float, top_k: int = 5,
              threshold: float | None = None, distinct: int | Distinct | None = None,
              rows: ArrayLike | None = None) -> SequenceResult:
        """Add one flattened query descriptor taken at ``stamp``; return its candidates.

        As :meth:`SequenceMatcher.update` (``rows``: the ends a prior allows), with the
        lines scored where the index's shortlists point (see the module docstring).
        ``scores`` holds the scored ends' sums (+inf elsewhere).
        """
        q64 = self._source.unit_query(query_descriptor)
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise FmapVprError(f'the stamp must be finite, got {stamp}')
        reason = self._admit(stamp)
        self._push_query(q64, stamp)
        slots = self._rows(self._count)
        offsets = frame_offsets(self._stamps[slots], self.frame_period)
        n = self.num_references
        for used in range(self._count, 0, -1):
            patterns = self._velocity_patterns(offsets[-used:])
            if patterns[:, 0].min() < n:
                break
        slots, span = slots[-used:], int(offsets[-used])
        self._move_samples()
        first = int(patterns[:, 0].min())  # every end from here on has a line
        sampled = (self._samples[:, None] + np.arange(SAMPLE_SPAN)).ravel()
        sampled = np.unique(sampled[(sampled >= first) & (sampled < n)])
        ends = np.union1d(self._ends(slots, patterns), sampled)
        pool = None  # the ends a candidate may take: all, or a prior's
        if rows is not None:
            allowed = np.unique(np.asarray(rows, dtype=np.int64))
            pool = allowed[(allowed >= first) & (allowed < n)]
            if pool.size <= GATE_EXACT:
                ends = np.union1d(ends, pool)
        line = self._line_scores(slots, patterns, ends)
        known_rows, known_d = self._known[slots[-1]]
        sims = 1.0 - known_d[np.searchsorted(known_rows, ends)]
        pick = np.ones(ends.size, dtype=bool)
        possible = n - first
        if pool is not None and pool.size:
            gated = np.isin(ends, pool)
            if np.isfinite(line[gated]).any():
                pick, possible = gated, pool.size
        bulk = self._bulk(line[pick], np.isin(ends[pick], sampled), possible)
        candidates = sparse_candidates(ends[pick], line[pick], sims[pick], self.window,
                                       self.obs_threshold, top_k, threshold, distinct, bulk)
        scores = np.full(n, np.inf, dtype=BUFFER_DTYPE)
        scores[ends] = line
        self.last_ends = int(ends.size)
        warming_up = self._count < self.params.length
        if not warming_up and self._poor_quality(candidates[0].quality):
            self._clear(RESET_POOR_QUALITY, keep_newest=True)
            reason = RESET_POOR_QUALITY
        return SequenceResult(candidates, scores, used, span, warming_up, reason)

    # -------------------------------------------------------------------- internals
    def _draw_samples(self, count: int) -> np.ndarray:
        """Return ``count`` random first ends of sample blocks."""
        return self._rng.integers(0, max(1, self.num_references - SAMPLE_SPAN + 1), count)

    def _move_samples(self) -> None:
        """Move the sample blocks on by one reference; redraw those that left the map."""
        self._samples += 1
        out = self._samples + SAMPLE_SPAN > self.num_references
        if out.any():
            self._samples[out] = self._draw_samples(int(out.sum()))

    @staticmethod
    def _bulk(scores: np.ndarray, sampled: np.ndarray, possible: int
              ) -> tuple[float, float] | None:
        """Return the expected best and worst line scores of the ends not scored.

        None when every one of the ``possible`` ends was scored. Line sums are sums of
        ``length`` contrast-normalised values, close to normal: the sample blocks' mean
        and spread give the expected extremes of the ``u`` ends not scored (the normal
        quantile ``1 - 1 / (u + 1)`` either side).
        """
        finite = np.isfinite(scores)
        unscored = possible - int(finite.sum())
        values = scores[finite & sampled]
        if unscored < 1 or values.size < 2:
            return None
        mean, spread = float(values.mean()), float(values.std(ddof=1))
        reach = spread * NormalDist().inv_cdf(1 - 1 / (unscored + 1))
        return mean - reach, mean + reach

    def _push_query(self, q64: np.ndarray, stamp: float) -> None:
        """Keep the unit query and its anchors in the next slot."""
        slot = self._head
        self._queries[slot] = q64
        ids = self._index.search(q64[None], self.anchors)[0]
        ids = ids[ids >= 0]  # most similar first
        self._anchors[slot] = np.unique(ids)
        self._leading = np.unique(ids[:NEWEST_ENDS])
        self._known[slot] = (_EMPTY_ROWS, _EMPTY_VALUES)
        if not self.params.contrast_window:  # the mean distance over all N: 1 - q . mean row
            self._centres[slot] = 1.0 - float(q64 @ self._mean_reference())
        self._stamps[slot] = stamp
        self._head = (self._head + 1) % self.params.length
        self._count = min(self._count + 1, self.params.length)

    def _mean_reference(self) -> np.ndarray:
        """Return the mean unit reference (one pass over the rows, on first use)."""
        if self._mean_row is None:
            total = np.zeros(self._source.dim)
            for _, block in self._source.rows.blocks():
                total += block.astype(np.float64).sum(axis=0)
            self._mean_row = total / self.num_references
        return self._mean_row

    def _ends(self, slots: np.ndarray, patterns: np.ndarray) -> np.ndarray:
        """Return the sorted ends whose line passes anchors of two buffered frames.

        And the newest frame's :data:`NEWEST_ENDS` most similar anchors (all of them while
        it is the only frame). A line through one frame's anchor alone is mostly scattered
        noise of the shortlists, and each such end makes every buffered frame compute the
        rows of its line (a million references: 9,300 instead of 2,800 rows a frame with
        all 128 newest anchors). At most :data:`MAX_ENDS`, those whose lines pass most
        anchors.
        """
        parts = [np.unique((self._anchors[slot][:, None] + patterns[:, i][None, :]).ravel())
                 for i, slot in enumerate(slots)]
        ends, votes = np.unique(np.concatenate(parts), return_counts=True)
        newest = self._anchors[slots[-1]] if len(slots) == 1 else self._leading
        keep = (votes >= 2) | np.isin(ends, newest)
        keep &= (ends >= patterns[:, 0].min()) & (ends < self.num_references)
        ends, votes = ends[keep], votes[keep]
        if ends.size > MAX_ENDS:
            ends = np.sort(ends[np.argsort(-votes, kind='stable')[:MAX_ENDS]])
        return ends

    def _line_scores(self, slots: np.ndarray, patterns: np.ndarray,
                     ends: np.ndarray) -> np.ndarray:
        """Return the best line sum / length per end (+inf where no line fits)."""
        n = self.num_references
        half = self.params.contrast_window // 2
        reads, needs = [], []
        for i in range(len(slots)):
            read = spread_rows(ends, -patterns[:, i], n)
            reads.append(read)
            needs.append(spread_rows(read, np.arange(-half, half + 1), n)
                         if self.params.contrast_window else read)
        self._fill(slots, needs)
        z = [self._contrast_at(slot, read) for slot, read in zip(slots, reads, strict=True)]
        best = np.full(ends.size, np.inf)
        for pattern in patterns:
            fit = ends >= pattern[0]
            if not fit.any():
                continue
            e = ends[fit]
            acc = np.zeros(e.size)
            for i, off in enumerate(pattern):
                acc += z[i][np.searchsorted(reads[i], e - off)]
            best[fit] = np.minimum(best[fit], acc)
        return best / self.params.length

    def _fill(self, slots: np.ndarray, needs: list[np.ndarray]) -> None:
        """Keep exactly the distances each slot's lines need, computing those not yet known.

        A slot's rows become its sorted ``need``: known values are looked up, missing ones
        computed: each frame's missing rows are read (in the stored dtype, sorted: read in
        place) and multiplied with its query in chunks that stay in the cache
        (:meth:`_products`). Reading a row shared by two frames twice costs less than
        gathering float32 copies from one block (a million references: 7,500 rows a frame).
        """
        looked_up = []
        for slot, need in zip(slots, needs, strict=True):
            known = self._known[slot][0]
            if known.size:
                pos = np.minimum(np.searchsorted(known, need), known.size - 1)
                looked_up.append((pos, known[pos] == need))
            else:
                looked_up.append((np.zeros(need.size, dtype=np.int64),
                                  np.zeros(need.size, dtype=bool)))
        missing = [need[~have] for need, (_, have) in zip(needs, looked_up, strict=True)]
        self.last_computed = int(sum(m.size for m in missing))
        for slot, need, new, (pos, have) in zip(slots, needs, missing, looked_up, strict=True):
            values = np.empty(need.size)
            values[have] = self._known[slot][1][pos[have]]
            if new.size:
                values[~have] = 1.0 - self._products(
                    self._source.rows.take(new), self._queries[slot]).astype(np.float64)
            self._known[slot] = (need, values)

    def _products(self, rows: np.ndarray, query: np.ndarray) -> np.ndarray:
        """Return ``rows @ query`` in float32, float16 rows converted chunk by chunk.

        A chunk's float32 copy stays in the cache for its product: converting all of a
        frame's rows first would write and read back tens of MB (measured: 1.2 against
        2.0 ms for 2000 rows of 3360 values).
        """
        if rows.dtype != np.float16:
            product: np.ndarray = as_float32(rows) @ query
            return product
        import torch

        out = np.empty(len(rows), dtype=np.float32)
        chunk = self._chunk
        source, into = torch.from_numpy(np.ascontiguousarray(rows)), torch.from_numpy(chunk)
        for start in range(0, len(rows), len(chunk)):
            stop = min(start + len(chunk), len(rows))
            into[:stop - start].copy_(source[start:stop])
            np.matmul(chunk[:stop - start], query, out=out[start:stop])
        return out

    def _contrast_at(self, slot: int, read: np.ndarray) -> np.ndarray:
        """Return the slot's contrast-normalised (or centred) distances at rows ``read``."""
        known, values = self._known[slot]
        at = np.searchsorted(known, read)
        d = values[at]
        if not self.params.contrast_window:
            centred: np.ndarray = d - self._centres[slot]
            return centred
        half, n = self.params.contrast_window // 2, self.num_references
        steps = np.arange(-half, half + 1)
        inside = (read[:, None] + steps >= 0) & (read[:, None] + steps < n)
        # every row of a read's window in the map is known (_fill), so the window is a
        # run of consecutive positions in the sorted known rows
        window = np.where(inside, values[np.clip(at[:, None] + steps, 0, known.size - 1)], 0.0)
        count = inside.sum(axis=1)
        mean = window.sum(axis=1) / count
        dev = np.where(inside, window - mean[:, None], 0.0)
        ss = np.einsum('ij,ij->i', dev, dev)  # (count - 1) x variance
        flat = (count <= 1) | (ss <= count * _NOISE ** 2)
        std = np.sqrt(np.where(flat, 1.0, ss / np.maximum(count - 1, 1)))
        return np.where(flat, 0.0, (d - mean) / std)
